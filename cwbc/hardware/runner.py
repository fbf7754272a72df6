"""The host control loop: handshake, then every cycle newest STATE -> controller -> guard -> SET.

:func:`run_robot` runs one session on an open port and returns a :class:`RunResult`; it never
raises for what happens on the robot -- a handshake refusal, stale telemetry, a NAK or FAULT,
a non-finite controller output, Ctrl-C -- each ends the run with ``STOP`` sent, the log
written and a :attr:`RunResult.stop_reason` with its :data:`EXIT_CODES` entry.

Sequence:

1. ``HELLO``; refuse (``HANDSHAKE``) unless the robot speaks protocol 1 and reports ``nq``
   actuators, the size of the robot description;
2. ``RESET`` (starting a run is the operator's clearance to move) and wait for ``ACK,RESET``;
3. wait for a ``STATE`` with ``nq`` values; refuse if it is outside the limits;
4. arm the monitors (stale telemetry, stalled loop; see :class:`~cwbc.hardware.link.RobotLink`)
   and loop at ``rate_hz`` for ``duration_s``: newest STATE -> ``controller.step`` with the
   reference at ``t + dt * (1..T)`` -> :class:`~cwbc.hardware.safety.CommandGuard` (limits,
   per-cycle rate limit, finiteness) -> ``SET``;
5. at the end, or on any fault, ``STOP`` (the robot holds position, latched until the next
   run's ``RESET``) and the summary.

A controller output that is NaN/inf or of the wrong shape is never sent: the host sends STOP
and ends with ``UNSAFE``.  An output outside the limits is clipped and counted (or, with
``strict_limits``, treated as unsafe).

Timing: cycles are scheduled at ``t0 + k dt``; a cycle that starts more than one period late
is an overrun, and the schedule skips ahead instead of bursting.  Achieved loop rate =
cycles / elapsed.  Latencies (host clock): ``ack_rtt`` (SET written -> its ACK read),
``state_age`` (newest STATE's arrival -> the cycle that uses it), ``sense_to_set`` (that
arrival -> the resulting SET written), ``controller`` (time in ``step``).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from .. import metrics as M
from ..control import Controller
from ..io import write_json_atomic
from ..model import tip as model_tip
from ..references import TRACKING_KINDS, Reference, load_csv_reference, make_reference
from ..robot import RobotSpec
from . import protocol as P
from .controllers import controller_horizon, make_controller
from .link import LinkError, RobotLink, RunLog, open_port
from .safety import CommandGuard, UnsafeCommand

if TYPE_CHECKING:
    import serial

logger = logging.getLogger(__name__)

__all__ = [
    "RunConfig",
    "RunResult",
    "EXIT_CODES",
    "run_robot",
    "run_on_port",
    "run_session",
    "make_run_reference",
    "tip_error_stats",
]

#: Exit status of ``cwbc run-robot`` for every way a run can end.
EXIT_CODES = {
    "COMPLETED": 0,
    "HANDSHAKE": 3,
    "STALE": 4,
    "NAK": 5,
    "FAULT": 6,
    "UNSAFE": 7,
    "LINK": 8,
    "CONTROLLER": 9,
    "STALL": 10,
    "INTERRUPTED": 130,
}


def _pos(v: Any, name: str, unit: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}), got {v!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"{name} must be a positive number ({unit}), got {v!r}")
    return f


@dataclass(frozen=True)
class RunConfig:
    """Settings of one hardware run (SI units).

    rate_hz : control rate (Hz).  duration_s : run length (s; None = the reference's).
    stale_s : STOP when no STATE arrived for this long (s).  stall_s : STOP when the loop sent no
    SET for this long (s; None = stale_s).  max_rate : largest actuation speed of any entry
    (m/s); the per-cycle step is ``max_rate / rate_hz``.  handshake_timeout_s : for HELLO,
    RESET and the first STATE (s).  strict_limits : out-of-limit controller output is unsafe
    (STOP) instead of clipped.  settle_s : tip-error statistics after this time count as steady
    state (s).  shape_feedback : when fresh SHAPE frames arrive, shift the reference handed to
    the controller by the measured tip offset ``tip_SHAPE - tip_model(q_STATE)``, low-pass
    filtered with weight ``shape_feedback_gain`` per cycle and capped at ``shape_feedback_max``
    (m): the nominal model then steers the *measured* tip onto the reference.
    """

    rate_hz: float = 100.0
    duration_s: float | None = None
    stale_s: float = 0.2
    stall_s: float | None = None
    max_rate: float = 0.05
    handshake_timeout_s: float = 2.0
    strict_limits: bool = False
    settle_s: float = 2.0
    shape_feedback: bool = False
    shape_feedback_gain: float = 0.2
    shape_feedback_max: float = 0.02

    def __post_init__(self) -> None:
        if not isinstance(self.shape_feedback, bool):
            raise ValueError(f"shape_feedback must be true or false, got {self.shape_feedback!r}")
        g = float(self.shape_feedback_gain)
        if not (0 < g <= 1):
            raise ValueError(f"shape_feedback_gain must be in (0, 1] (low-pass weight per cycle), got {g}")
        _pos(self.shape_feedback_max, "shape_feedback_max", "m")
        _pos(self.rate_hz, "rate_hz", "Hz")
        if self.duration_s is not None:
            _pos(self.duration_s, "duration_s", "s")
        _pos(self.stale_s, "stale_s", "s")
        if self.stall_s is not None:
            _pos(self.stall_s, "stall_s", "s")
        _pos(self.max_rate, "max_rate", "m/s")
        _pos(self.handshake_timeout_s, "handshake_timeout_s", "s")
        if not (math.isfinite(float(self.settle_s)) and self.settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0 s, got {self.settle_s!r}")
        if 1.0 / self.rate_hz >= self.stale_s:
            raise ValueError(
                f"the control period 1/rate_hz = {1 / self.rate_hz:g} s must be shorter than stale_s = {self.stale_s:g} s"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class RunResult:
    """What happened.  ``stop_reason`` is a key of :data:`EXIT_CODES`; arrays are per cycle."""

    stop_reason: str
    message: str
    exit_code: int
    stats: dict[str, Any] = field(default_factory=dict)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q_meas: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    q_cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    tip_ref: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def ok(self) -> bool:
        return self.exit_code == 0

    def summary(self) -> dict[str, Any]:
        return {"stop_reason": self.stop_reason, "message": self.message, "exit_code": self.exit_code, **self.stats}


class TipReference(Protocol):
    """What a run follows: tip positions ``(..., 3)`` (m) at times ``t (...,)`` (s) from the first
    cycle (a :class:`cwbc.references.Reference`, or any object with ``positions``)."""

    def positions(self, t: ArrayLike) -> np.ndarray: ...


def _ref_fn(reference: TipReference | Callable[[ArrayLike], np.ndarray]) -> Callable[[ArrayLike], np.ndarray]:
    if hasattr(reference, "positions"):
        return reference.positions
    if callable(reference):
        return reference
    raise ValueError("reference must have positions(t) -> (..., 3) or be callable")


def _pct(x: list[float] | np.ndarray, scale: float = 1e3) -> dict[str, float]:
    """:func:`cwbc.metrics.distribution` of ``x`` (s) in ms."""
    return M.distribution(x, scale)


def _mm(stats: dict[str, float], prefix: str, settle_s: float | None = None) -> dict[str, Any]:
    """The run-wide and steady-state keys of :func:`cwbc.metrics.tracking_metrics` in mm
    (steady-state keys only where a sample lies after the window)."""
    out: dict[str, Any] = {f"{prefix}_{k}_mm": stats[k] * 1e3 for k in ("rmse", "mean", "max")}
    if settle_s is not None:
        out["settle_s"] = float(settle_s)
    if math.isfinite(stats["ss_mean"]):
        out[f"{prefix}_ss_mean_mm"] = stats["ss_mean"] * 1e3
        out[f"{prefix}_ss_max_mm"] = stats["ss_max"] * 1e3
    return out


def tip_error_stats(
    spec: RobotSpec, t: np.ndarray, q: np.ndarray, tip_ref: np.ndarray, settle_s: float
) -> dict[str, Any]:
    """Tip error of measured actuation ``q (N, nq)`` against ``tip_ref (N, 3)`` at times ``t (N,)``
    (nominal kinematics), in millimetres: rmse, mean, max and steady-state mean/max (t >= settle_s),
    computed by :mod:`cwbc.metrics` like the simulation's.

    The first cycle is left out: its measurement precedes every command (the simulation's
    series, :mod:`cwbc.sim.trial`, likewise starts after the first command)."""
    if len(t) < 2:
        return {}
    t, q, tip_ref = t[1:], q[1:], tip_ref[1:]
    e = M.tip_errors(model_tip(spec, q), tip_ref)
    return _mm(M.tracking_metrics(t, e, settle_s), "tip", settle_s)


def measured_tip_stats(t: np.ndarray, shape_tip: np.ndarray, tip_ref: np.ndarray, settle_s: float) -> dict[str, Any]:
    """Tip error of the *measured* tip -- the last point of each SHAPE frame received during the
    loop, ``shape_tip (S, 3)`` at its arrival times ``t (S,)`` (s since the loop started) --
    against the reference at those times ``tip_ref (S, 3)``; mm.  Each SHAPE frame counts once.
    (Arrival time, not the robot's ``t_ms``: the transit, under a millisecond on a pty, is
    included in the error.)"""
    shape_tip = np.asarray(shape_tip, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(shape_tip), axis=-1)
    if not ok.any():
        return {}
    e = M.tip_errors(shape_tip[ok], np.asarray(tip_ref, dtype=float)[ok])
    return {"shape_frames": int(ok.sum()), **_mm(M.tracking_metrics(np.asarray(t)[ok], e, settle_s), "shape_tip")}


def run_on_port(
    port: str,
    spec: RobotSpec,
    controller: Controller,
    reference: TipReference | Callable[[ArrayLike], np.ndarray],
    config: RunConfig = RunConfig(),
    baud: int = P.DEFAULT_BAUD,
    log_path: str | os.PathLike[str] | None = None,
    meta: dict[str, Any] | None = None,
    log: RunLog | None = None,
) -> RunResult:
    """Open ``port`` (device path or pyserial URL) and :func:`run_robot` on it.  The log goes to
    ``log_path``, or into ``log`` when the caller has opened it already."""
    log = RunLog(log_path) if log is None else log
    try:
        ser = open_port(port, baud)
    except LinkError as exc:
        log.event(
            "header", kind="run-robot", version=1, robot_toml=spec.to_toml_string(), config=config.to_dict(), port=port
        )
        log.event("end", stop_reason="LINK", message=str(exc), exit_code=EXIT_CODES["LINK"])
        log.close()
        return RunResult("LINK", str(exc), EXIT_CODES["LINK"])
    return run_robot(
        ser, spec, controller, reference, config, log=log, meta={"port": port, "baud": baud, **(meta or {})}
    )


class _Interrupts:
    """Ctrl-C and SIGTERM during a session become a flag that the loop checks at safe points
    (:meth:`check` raises ``KeyboardInterrupt`` there).  A ``KeyboardInterrupt`` raised
    asynchronously inside ``threading.Event.wait`` can leave the event's internal lock held; the
    STOP that follows would then deadlock on it (seen as a hung ``run-robot`` after Ctrl-C).  Only
    the main thread can install signal handlers; elsewhere this does nothing."""

    def __init__(self) -> None:
        self.hit = False
        self._old: dict[int, Any] = {}  # signal -> the handler it had (whatever signal.signal returned)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.hit = True

    def install(self) -> _Interrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old.clear()


def run_robot(
    ser: serial.SerialBase,
    spec: RobotSpec,
    controller: Controller,
    reference: TipReference | Callable[[ArrayLike], np.ndarray],
    config: RunConfig = RunConfig(),
    log: RunLog | None = None,
    meta: dict[str, Any] | None = None,
) -> RunResult:
    """One hardware session on an open pyserial port ``ser`` (see the module docstring).

    ``controller``: a :class:`cwbc.control.Controller`; ``reference``: a
    :class:`cwbc.references.Reference` (or anything with ``positions(t) -> (..., 3)``) -- its time
    0 is the first cycle.
    """
    if not isinstance(controller, Controller):
        raise ValueError(
            f"controller must be a cwbc.control.Controller (reset(seed=None), step(q, tip_ref, shape_ref=None, "
            f"obstacles=None), info), got {type(controller).__name__}"
        )
    log = log or RunLog(None)
    ref = _ref_fn(reference)
    duration = config.duration_s if config.duration_s is not None else getattr(reference, "duration", None)
    if duration is None:
        raise ValueError("duration_s is needed when the reference has no duration")
    dt = config.dt
    horizon = controller_horizon(controller)
    log.event(
        "header",
        kind="run-robot",
        version=1,
        protocol=P.PROTOCOL_VERSION,
        robot_toml=spec.to_toml_string(),
        config=config.to_dict(),
        horizon=horizon,
        duration_s=float(duration),
        reference=(reference.describe() if hasattr(reference, "describe") else str(reference)),
        controller=type(controller).__name__,
        **(meta or {}),
    )
    link = RobotLink(ser, spec.nq, log, stale_s=config.stale_s, stall_s=config.stall_s or config.stale_s)
    link.start()
    rec_t: list[float] = []
    rec_q: list[np.ndarray] = []
    rec_cmd: list[np.ndarray] = []
    rec_ref: list[np.ndarray] = []
    rec_shapes: list[tuple[float, np.ndarray, np.ndarray]] = []
    last_shape_t = None
    offset = np.zeros(3)
    ctrl_times: list[float] = []
    state_age: list[float] = []
    sense_to_set: list[float] = []
    periods: list[float] = []
    overruns = 0
    guard: CommandGuard | None = None
    reason, message = "COMPLETED", "run completed"
    hello = None
    t_loop0 = t_end = None
    intr = _Interrupts().install()
    try:
        # ------------------------------------------------------------ handshake
        to = config.handshake_timeout_s
        try:
            hello = link.hello(timeout=to)
        except LinkError as exc:
            raise _Refuse(str(exc)) from None
        intr.check()
        log.event("hello", version=hello.version, n_actuators=hello.n_actuators, firmware=hello.firmware)
        if hello.version != P.PROTOCOL_VERSION:
            raise _Refuse(f"robot speaks protocol version {hello.version}; this host speaks {P.PROTOCOL_VERSION}")
        if hello.n_actuators != spec.nq:
            raise _Refuse(
                f"robot '{hello.firmware}' reports {hello.n_actuators} actuators but the robot description "
                f"'{spec.name}' has nq = {spec.nq} ({spec.n_segments} segments x 3); refusing to start -- "
                "pass the matching --robot file"
            )
        if not link.request(P.Reset(), "RESET", to):
            raise _Refuse(f"robot did not acknowledge RESET within {to:g} s")
        t_reset = log.now()
        intr.check()
        st = link.wait_state(to, newer_than=t_reset)
        intr.check()
        if st is None:
            raise _Refuse(f"no STATE with {spec.nq} values within {to:g} s after RESET")
        late = [f for f in link.faults if f[0] >= t_reset]
        if late:
            raise _Refuse(f"robot reported FAULT {late[-1][1]}: {late[-1][2]} right after RESET; refusing to start")
        try:
            guard = CommandGuard(
                spec,
                CommandGuard.max_step_from_rate(config.max_rate, dt),
                st.q,
                strict=config.strict_limits,
            )
        except ValueError as exc:
            raise _Refuse(str(exc)) from None
        controller.reset()
        # ------------------------------------------------------------ loop
        link.arm()
        t_loop0 = log.now()
        log.event("start", t=t_loop0, q0=st.q)
        k = 0
        last_start = None
        while True:
            t_sched = t_loop0 + k * dt
            wait = t_sched - log.now()
            if wait > 0 and link.stopped.wait(wait):
                break
            intr.check()
            if link.stopped.is_set():
                break
            t_start = log.now()
            rel = t_start - t_loop0
            if rel >= duration:
                break
            if last_start is not None:
                periods.append(t_start - last_start)
            last_start = t_start
            if t_start - t_sched > dt:
                overruns += 1
                k = int((t_start - t_loop0) / dt)  # skip ahead, do not burst
            st = link.latest_state()
            assert st is not None
            tip_ref = np.asarray(ref(rel + dt * np.arange(1, horizon + 1)), dtype=float)
            sh = link.latest_shape()
            shape_tip = sh[1][-1] if (sh is not None and t_start - sh[0] <= config.stale_s) else None
            # sh is not None whenever shape_tip is (hence the ignores)
            if shape_tip is not None and sh[0] != last_shape_t:  # type: ignore[index]  # a new SHAPE: score it at its own time
                last_shape_t = sh[0]  # type: ignore[index]
                rel_sh = sh[0] - t_loop0  # type: ignore[index]
                rec_shapes.append((rel_sh, shape_tip, np.asarray(ref(rel_sh), dtype=float)))
            if config.shape_feedback and shape_tip is not None:
                q_in = np.clip(st.q, spec.q_min, spec.q_max)
                seen = shape_tip - model_tip(spec, q_in)
                offset = offset + config.shape_feedback_gain * (seen - offset)
                norm = float(np.linalg.norm(offset))
                if norm > config.shape_feedback_max:
                    offset *= config.shape_feedback_max / norm
                tip_ref = tip_ref - offset
            tc = time.perf_counter()
            try:
                # sensor noise may put a measurement a hair outside the limits; controllers
                # expect q inside them (the raw measurement is what the log keeps)
                u = controller.step(np.clip(st.q, spec.q_min, spec.q_max), tip_ref, shape_ref=None, obstacles=None)
            except Exception as exc:  # a controller bug must still stop the robot
                link.stop("CONTROLLER", f"controller raised {type(exc).__name__}: {exc}")
                break
            ctrl_times.append(time.perf_counter() - tc)
            try:
                cmd = guard(u)
            except UnsafeCommand as exc:
                link.stop("UNSAFE", f"unsafe controller output never sent: {exc}")
                break
            if link.send_set(cmd) is None:
                break
            t_sent = log.now()
            state_age.append(t_start - st.t_rx)
            sense_to_set.append(t_sent - st.t_rx)
            rec_t.append(rel)
            rec_q.append(st.q)
            rec_cmd.append(cmd)
            rec_ref.append(np.asarray(ref(rel), dtype=float))
            extra = {} if shape_tip is None else {"shape_t": round(sh[0] - t_loop0, 6), "shape_tip": shape_tip}  # type: ignore[index]
            if config.shape_feedback:
                extra["offset"] = offset
            log.event(
                "cycle",
                t=t_sent,
                k=k,
                t_cycle=round(rel, 6),
                state_seq=st.seq,
                q=st.q,
                ref=rec_ref[-1],
                ctrl_ms=round(ctrl_times[-1] * 1e3, 4),
                **extra,
            )
            k += 1
        t_end = log.now()
    except _Refuse as exc:
        reason, message = "HANDSHAKE", str(exc)
    except KeyboardInterrupt:
        reason, message = "INTERRUPTED", "interrupted by the user (Ctrl-C)"
    finally:
        if link.stop_info is None:
            link.stop(reason, message)
        info = link.stop_info
        assert info is not None
        reason, message = info.reason, info.message
        stop_acked = link.wait_stop_ack(0.3)
        link.disarm()
        link.close()
        intr.restore()
    if t_end is None:
        t_end = log.now()
    cycles = len(rec_t)
    elapsed = (t_end - t_loop0) if t_loop0 is not None else 0.0
    t_arr = np.asarray(rec_t)
    q_arr = np.asarray(rec_q).reshape(-1, spec.nq)
    cmd_arr = np.asarray(rec_cmd).reshape(-1, spec.nq)
    ref_arr = np.asarray(rec_ref).reshape(-1, 3)
    stats: dict[str, Any] = {
        "robot": spec.name,
        "firmware": hello.firmware if hello else None,
        "cycles": cycles,
        "elapsed_s": elapsed,
        "loop_rate_hz": (cycles / elapsed) if elapsed > 0 else 0.0,
        "target_rate_hz": config.rate_hz,
        "overruns": overruns,
        "period_ms": _pct(periods),
        "controller_ms": _pct(ctrl_times),
        "ack_rtt_ms": _pct(link.rtts),
        "state_age_ms": _pct(state_age),
        "sense_to_set_ms": _pct(sense_to_set),
        "state_extra_delay_ms": _pct(link.state_delays),
        "link": link.counters(),
        "guard": guard.counters() if guard else {},
        "stop_acked": stop_acked,
        "stop_t_s": info.t,
        "faults": [list(f) for f in link.faults],
        "naks": [list(n) for n in link.naks],
    }
    if cycles:
        stats.update(tip_error_stats(spec, t_arr, q_arr, ref_arr, config.settle_s))
        if rec_shapes:
            stats.update(
                measured_tip_stats(
                    np.array([r[0] for r in rec_shapes]),
                    np.array([r[1] for r in rec_shapes]),
                    np.array([r[2] for r in rec_shapes]),
                    config.settle_s,
                )
            )
    code = EXIT_CODES[reason]
    log.event("end", stop_reason=reason, message=message, exit_code=code, summary=stats)
    logger.info("run-robot stopped: %s (%s), exit code %d", reason, message, code)
    log.close()
    return RunResult(reason, message, code, stats, t_arr, q_arr, cmd_arr, ref_arr)


class _Refuse(Exception):
    """Internal: the handshake refused to start."""


def make_run_reference(
    scenario: str | None = None,
    csv_path: str | os.PathLike[str] | None = None,
    seed: int = 0,
    duration: float | None = None,
) -> Reference:
    """The tip reference of a hardware run: one of the paper's tracking references
    (``cwbc.references.TRACKING_KINDS``, parameters drawn from ``seed``) or a CSV file
    (``t,x,y,z``).  Exactly one of ``scenario`` and ``csv_path`` must be given."""
    if (scenario is None) == (csv_path is None):
        raise ValueError("give exactly one of a scenario (e.g. 'circle') and a reference CSV file")
    if csv_path is not None:
        return load_csv_reference(csv_path)
    if scenario not in TRACKING_KINDS:
        raise ValueError(f"scenario must be one of {TRACKING_KINDS}, got {scenario!r}")
    return make_reference(scenario, np.random.default_rng(seed), duration=duration)


def run_session(
    port: str,
    spec: RobotSpec,
    controller_name: str,
    reference: TipReference | Callable[[ArrayLike], np.ndarray],
    config: RunConfig,
    baud: int = P.DEFAULT_BAUD,
    log_path: str | os.PathLike[str] | None = None,
    controller_options: dict[str, Any] | None = None,
) -> tuple[RunResult, Path | None]:
    """Build the controller by name, :func:`run_on_port`, and write the summary next to the log
    (``<log>.summary.json``, atomically).  Returns the result and the summary path (or None)."""
    ctrl = make_controller(controller_name, spec, config.dt, controller_options)
    res = run_on_port(
        port,
        spec,
        ctrl,
        reference,
        config,
        baud=baud,
        log_path=log_path,
        meta={"controller_name": controller_name, "controller_options": controller_options or {}},
    )
    summary_path = None
    if log_path is not None:
        summary_path = Path(str(log_path) + ".summary.json")
        write_json_atomic(summary_path, res.summary())
    return res, summary_path
