"""Hardware: wire protocol v1, the host driver with its watchdog and safety gate, and a robot
emulator on a pty or socket.  (Figures from a run-robot log: :mod:`cwbc.teleop.replay`.)

* :mod:`.protocol` -- frames, CRC-16/CCITT-FALSE, encoder/decoder, :class:`FrameReader`;
* :mod:`.safety` -- :class:`CommandGuard` (limits, per-cycle rate limit, finiteness);
* :mod:`.link` -- :class:`RobotLink` (reader thread, stale/NAK/FAULT -> STOP), :class:`RunLog`;
* :mod:`.host` -- the safety host every session runs on (handshake, SHAPE check, STOP), exit codes;
* :mod:`.runner` -- :func:`run_robot` / :func:`run_on_port`, :class:`RunConfig` (``cwbc run-robot``);
* :mod:`.collect` -- :func:`collect_on_port`, :class:`CollectConfig` (``cwbc collect-dataset``);
* :mod:`.shape_task` -- the shape reference file and the measured shape error;
* :mod:`.emulator` -- :class:`RobotEmulator`, :class:`EmulatorConfig`;
* :mod:`.controllers` -- :func:`make_controller` (``mppi``, ``hold``, ``python:MODULE:FACTORY``).

The wire format is specified in ``docs/reference/protocol.md``.
"""

from .collect import CollectConfig, CollectResult, collect_dataset, collect_on_port
from .controllers import HoldController, make_controller
from .emulator import EmulatorConfig, RobotEmulator
from .link import LinkError, RobotLink, RunLog, open_port
from .protocol import FrameError, FrameReader, crc16, decode, encode
from .runner import EXIT_CODES, RunConfig, RunResult, make_run_reference, run_on_port, run_robot, run_session
from .safety import CommandGuard, UnsafeCommand

__all__ = [
    "CollectConfig",
    "CollectResult",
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
    "collect_dataset",
    "collect_on_port",
    "crc16",
    "decode",
    "encode",
    "make_controller",
    "make_run_reference",
    "open_port",
    "run_on_port",
    "run_robot",
    "run_session",
]
