"""A live session on a robot (or ``cwbc emulate-robot``) through the hardware host.

:func:`run_control_on_robot` runs the cycle of :mod:`cwbc.teleop.session` inside the hardware
host loop (:func:`cwbc.hardware.runner.run_robot`: wire protocol v1, handshake, stale-telemetry
watchdog, command guard, STOP at the end): the session acts as the host's controller
(:class:`_HardwareAdapter`) on the measured actuation, and its log events go into the host's
``run-robot`` log.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..control import ControlInfo, Controller, TaskManager
from ..hardware import protocol as P
from ..hardware.link import RunLog
from ..hardware.runner import RunConfig, run_on_port
from ..model import backbone
from ..robot import RobotSpec
from .display import Display
from .operators import Operator
from .session import LiveConfig, LiveResult, _duration, _Log, _Session

__all__ = ["run_control_on_robot"]


class _HardwareAdapter:
    """The session as a controller for the hardware host loop (a :class:`cwbc.control.Controller`,
    which the host requires): it ignores the host's reference and runs the tele-operation cycle on
    the measured actuation; ``info`` is the managed controller's."""

    def __init__(self, sess: _Session, spec: RobotSpec, dt: float) -> None:
        self.sess, self.spec, self.dt = sess, spec, dt
        self.config = sess.managed.config
        self.k = 0
        self.pending: tuple[float, np.ndarray, np.ndarray] | None = None
        self.info: ControlInfo | None = None

    def reset(self, seed: int | None = None) -> None:
        self.sess.managed.reset(seed)
        self.info = None
        self.k = 0

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: object = None
    ) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        t = self.k * self.dt
        if self.pending is not None:  # record the previous cycle with the actuation measured now
            t_prev, q_prev, u_prev = self.pending
            self.sess.record(t, q, u_prev, backbone(self.spec, q, self.sess.pps))
        u = self.sess.control(t, q)
        self.info = self.sess.managed.info
        if self.sess.quit:
            raise KeyboardInterrupt  # the host loop sends STOP and writes its log
        self.pending = (t, q, u)
        self.k += 1
        return u

    def positions(self, t: ArrayLike) -> np.ndarray:
        tip = self.sess.virtual.tip()
        return np.broadcast_to(tip, np.shape(t) + (3,)).copy()


def run_control_on_robot(
    port: str,
    spec: RobotSpec,
    operator: Operator,
    controller: Controller,
    manager: TaskManager,
    config: LiveConfig = LiveConfig(),
    log_path: str | os.PathLike[str] | None = None,
    display: Display | Sequence[Display] | None = None,
    baud: int | None = None,
    max_rate: float | None = None,
) -> LiveResult:
    """Tele-operate a robot (or ``cwbc emulate-robot``) on ``port`` through the hardware host
    (wire protocol v1).  The log is the host's ``run-robot`` log (``cwbc replay`` reads it) with
    a ``teleop`` header entry and the tele-operation ``command`` events.  The actuation is the
    robot's measurement; shapes are the nominal model of it (no shape sensing assumed)."""
    rl = RunLog(log_path)

    class _Bridge(_Log):
        """The session's events into the host's run log (this object opens no file of its own)."""

        def __init__(self) -> None:
            super().__init__(None)
            self.path = rl.path

        def event(self, name: str, **data: Any) -> None:
            if name == "header":  # the host writes its own header; keep ours as an event
                name = "teleop_header"
            if name != "cycle":
                rl.event(name, **data)

        def close(self) -> None:
            pass

    sess = _Session(spec, operator, controller, manager, config, _Bridge(), display, f"robot:{port}")
    adapter = _HardwareAdapter(sess, spec, config.dt)
    duration = _duration(config, operator)
    rc = RunConfig(
        rate_hz=1.0 / config.dt,
        duration_s=duration,
        max_rate=max_rate or manager.settings.rate_limit,
        stale_s=max(0.2, 3 * config.dt),
    )
    t0 = time.perf_counter()
    res = run_on_port(port, spec, adapter, adapter, rc, baud=baud or P.DEFAULT_BAUD, log=rl, meta={"teleop": True})
    wall = time.perf_counter() - t0
    reason = res.stop_reason
    if reason == "INTERRUPTED" and sess.quit:
        reason = "QUIT"
    stats = sess.stats(wall)
    stats.update({"stop_reason": reason, "hardware": res.summary()})
    close = getattr(operator, "close", None)
    if close is not None:
        close()
    code = 0 if reason in ("COMPLETED", "QUIT") else res.exit_code
    return LiveResult(
        sess.arrays(), list(manager.history), stats, reason, code, None if log_path is None else Path(log_path)
    )
