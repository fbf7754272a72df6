"""Hardware: wire protocol v1, the host driver with its watchdog and safety gate, a robot
emulator on a pty or socket, and log replay.

* :mod:`.protocol` -- frames, CRC-16/CCITT-FALSE, encoder/decoder, :class:`FrameReader`;
* :mod:`.safety` -- :class:`CommandGuard` (limits, per-cycle rate limit, finiteness);
* :mod:`.link` -- :class:`RobotLink` (reader thread, stale/NAK/FAULT -> STOP), :class:`RunLog`;
* :mod:`.runner` -- :func:`run_robot` / :func:`run_on_port`, :class:`RunConfig`, exit codes;
* :mod:`.emulator` -- :class:`RobotEmulator`, :class:`EmulatorConfig`;
* :mod:`.replay` -- :func:`load_log`, :func:`replay` (figures from a run-robot log).

The wire format is specified in ``docs/protocol.md``.
"""

from .controllers import HoldController, make_controller
from .emulator import EmulatorConfig, RobotEmulator
from .link import LinkError, RobotLink, RunLog, open_port
from .protocol import FrameError, FrameReader, crc16, decode, encode
from .replay import load_log, replay
from .runner import EXIT_CODES, RunConfig, RunResult, make_run_reference, run_on_port, run_robot, run_session
from .safety import CommandGuard, UnsafeCommand

__all__ = [
    "CommandGuard",
    "EXIT_CODES",
    "EmulatorConfig",
    "FrameError",
    "FrameReader",
    "HoldController",
    "LinkError",
    "RobotEmulator",
    "RobotLink",
    "RunConfig",
    "RunLog",
    "RunResult",
    "UnsafeCommand",
    "crc16",
    "decode",
    "encode",
    "load_log",
    "make_controller",
    "make_run_reference",
    "open_port",
    "replay",
    "run_on_port",
    "run_robot",
    "run_session",
]
