"""The host control loop: handshake, then every cycle newest STATE -> controller -> guard -> SET.

:func:`run_robot` runs one session on an open port and returns a :class:`RunResult`; it never
raises for what happens on the robot -- a handshake refusal, stale telemetry, a NAK or FAULT,
a non-finite controller output, Ctrl-C -- each ends the run with ``STOP`` sent, the log
written and a :attr:`RunResult.stop_reason` with its :data:`EXIT_CODES` entry.

Sequence:

1. the safety host's handshake (:func:`cwbc.hardware.host.handshake`): ``HELLO`` (protocol 1,
   ``nq`` actuators), ``RESET`` (starting a run is the operator's clearance to move), the first
   ``STATE`` inside the limits; with shape feedback or a shape reference, a ``SHAPE`` frame within
   ``shape_timeout_s`` whose point count fits (:func:`cwbc.hardware.host.require_shape`);
2. arm the monitors (stale telemetry, stalled loop; see :class:`~cwbc.hardware.link.RobotLink`)
   and loop at ``rate_hz`` for ``duration_s``: newest STATE -> ``controller.step`` with the
   reference at ``t + dt * (1..T)`` -> :class:`~cwbc.hardware.safety.CommandGuard` (limits,
   per-cycle rate limit, finiteness) -> ``SET``;
3. at the end, or on any fault, ``STOP`` (the robot holds position, latched until the next
   run's ``RESET``) and the summary.

A controller output that is NaN/inf or of the wrong shape is never sent: the host sends STOP
and ends with ``UNSAFE``.  An output outside the limits is clipped and counted (or, with
``strict_limits``, treated as unsafe).

Shape: every fresh ``SHAPE`` frame is paired with the measured actuation at its robot time
(``t_ms``, interpolated between the STATE frames around it), resampled to the controller's points
per segment, given to a :class:`cwbc.control.ShapeSensing` controller (``shape_feedback``:
whole-shape feedback, the controller's model corrected by the offset of every measured point),
and scored: the measured tip against the tip reference, the mean point distance against the shape
reference.  Every cycle event of the log carries the seq of the SET it sent, the tip reference
(``ref``) and shape reference (``shape_ref``) as the task gives them, before any feedback
correction, and on a fresh SHAPE the measured tip error (``shape_tip_err_mm``) and shape error
(``shape_err_mm``).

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
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from .. import metrics as M
from .._checks import bounded, flag, validate_fields
from ..control import Controller, ShapeSensing
from ..experiment import provenance
from ..io import write_json_atomic
from ..model import tip as model_tip
from ..references import TRACKING_KINDS, Reference, load_csv_reference, make_reference
from ..robot import RobotSpec
from . import protocol as P
from .controllers import controller_horizon, load_model, make_controller
from .host import EXIT_CODES, Handshake, Interrupts, Schedule, SessionEnd, handshake, require_shape, resample
from .link import LinkError, RobotLink, RunLog, ShapeSample, open_port
from .safety import CommandGuard, UnsafeCommand
from .shape_task import hold_reference, load_shape_reference, shape_error_stats

if TYPE_CHECKING:
    import serial

logger = logging.getLogger(__name__)

#: Backbone sampling of a shape reference for a controller that has none of its own.
DEFAULT_POINTS_PER_SEGMENT = 10

__all__ = [
    "RunConfig",
    "RunResult",
    "EXIT_CODES",
    "run_robot",
    "run_on_port",
    "run_session",
    "make_run_reference",
    "tip_error_stats",
    "measured_tip_stats",
    "controller_points_per_segment",
]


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

    rate_hz: float = bounded(100.0, gt=0, unit="Hz")
    duration_s: float | None = bounded(None, gt=0, optional=True, unit="s")
    stale_s: float = bounded(0.2, gt=0, unit="s")
    stall_s: float | None = bounded(None, gt=0, optional=True, unit="s")
    max_rate: float = bounded(0.05, gt=0, unit="m/s")
    handshake_timeout_s: float = bounded(2.0, gt=0, unit="s")
    strict_limits: bool = False
    settle_s: float = bounded(2.0, ge=0, unit="s")
    shape_feedback: bool = flag(False)
    tip_feedback: bool = flag(False)
    tip_feedback_gain: float = bounded(0.2, gt=0, le=1, unit="(low-pass weight per cycle)")
    tip_feedback_max: float = bounded(0.02, gt=0, unit="m")
    shape_timeout_s: float = bounded(2.0, gt=0, unit="s")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.shape_feedback and self.tip_feedback:
            raise ValueError("give shape_feedback (whole shape) or tip_feedback (tip only), not both")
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
    out = {"shape_frames": int(ok.sum()), **_mm(M.tracking_metrics(np.asarray(t)[ok], e, settle_s), "shape_tip")}
    out["shape_tip_final_mm"] = float(e[-1]) * 1e3
    return out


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
    shape_reference: np.ndarray | None = None,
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
        ser,
        spec,
        controller,
        reference,
        config,
        log=log,
        meta={"port": port, "baud": baud, **(meta or {})},
        shape_reference=shape_reference,
    )


def controller_points_per_segment(controller: object) -> int | None:
    """The backbone sampling a controller plans with: ``points_per_segment`` of a
    :class:`cwbc.control.ShapeSensing` controller, else of its ``config`` (None if it has none)."""
    for obj in (controller, getattr(controller, "config", None)):
        v = getattr(obj, "points_per_segment", None)
        if isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1:
            return int(v)
    return None


class _ShapeTracker:
    """The loop's view of the SHAPE stream: each fresh frame is paired with the measured actuation
    at its robot time, resampled to the controller's sampling, given to a shape-sensing controller
    and scored against the task (measured tip and, with a shape reference, the mean shape error)."""

    def __init__(self, link: RobotLink, spec: RobotSpec, pps_in: int, stride: int, max_gap_s: float) -> None:
        self.link, self.spec = link, spec
        self.pps_in, self.stride, self.max_gap_s = pps_in, stride, max_gap_s
        self.pending: ShapeSample | None = None
        self.last_t_rx: float | None = None
        self.n_unpaired = 0
        self.n_observed = 0

    def fresh(self, now: float, stale_s: float) -> tuple[ShapeSample, np.ndarray | None] | None:
        """The newest SHAPE not seen before (and at most ``stale_s`` old), with the actuation at
        its robot time (None while no STATE after it is in hand); None when there is none."""
        sh = self.link.latest_shape_sample()
        if sh is not None and sh.t_rx != self.last_t_rx:
            self.last_t_rx = sh.t_rx
            if self.pending is not None:
                self.n_unpaired += 1  # superseded before a later STATE paired it
            self.pending = sh
        sh = self.pending
        if sh is None:
            return None
        if now - sh.t_rx > stale_s:
            self.pending = None
            self.n_unpaired += 1
            return None
        q = self.link.actuation_at(sh.t_ms, self.max_gap_s)
        if q is not None:
            self.pending = None
        return sh, q

    def points(self, sh: ShapeSample) -> np.ndarray:
        return resample(sh.points, self.spec, self.pps_in, self.stride)


def run_robot(
    ser: serial.SerialBase,
    spec: RobotSpec,
    controller: Controller,
    reference: TipReference | Callable[[ArrayLike], np.ndarray],
    config: RunConfig = RunConfig(),
    log: RunLog | None = None,
    meta: dict[str, Any] | None = None,
    shape_reference: np.ndarray | None = None,
) -> RunResult:
    """One hardware session on an open pyserial port ``ser`` (see the module docstring).

    ``controller``: a :class:`cwbc.control.Controller`; ``reference``: a
    :class:`cwbc.references.Reference` (or anything with ``positions(t) -> (..., 3)``) -- its time
    0 is the first cycle; ``shape_reference``: a backbone ``(m, 3)`` to hold (m), at the
    controller's points per segment (:func:`cwbc.hardware.shape_task.load_shape_reference`).
    With ``config.shape_feedback`` the controller must be a :class:`cwbc.control.ShapeSensing`
    one (:func:`cwbc.hardware.controllers.make_controller` with ``shape_feedback=True``).
    """
    if not isinstance(controller, Controller):
        raise ValueError(
            f"controller must be a cwbc.control.Controller (reset(seed=None), step(q, tip_ref, shape_ref=None, "
            f"obstacles=None), info), got {type(controller).__name__}"
        )
    sensing = controller if isinstance(controller, ShapeSensing) else None
    if config.shape_feedback and sensing is None:
        raise ValueError(
            "shape_feedback needs a controller that plans with the shape-corrected model (a "
            "cwbc.control.ShapeSensing controller, e.g. make_controller('mppi', ..., shape_feedback=True)); "
            f"got {type(controller).__name__} -- use tip_feedback for controllers without a model"
        )
    pps_ctrl = controller_points_per_segment(controller)
    shape_ref = None
    if shape_reference is not None:
        shape_ref = np.asarray(shape_reference, dtype=float)
        want = spec.n_segments * (pps_ctrl or shape_ref.shape[0] // spec.n_segments)
        if shape_ref.shape != (want, 3) or not np.all(np.isfinite(shape_ref)):
            raise ValueError(
                f"shape_reference must be ({want}, 3) finite points (the controller's "
                f"{pps_ctrl} points per segment), got shape {shape_ref.shape}"
            )
        pps_ctrl = want // spec.n_segments
    log = log or RunLog(None)
    ref = _ref_fn(reference)
    duration = config.duration_s if config.duration_s is not None else getattr(reference, "duration", None)
    if duration is None:
        raise ValueError("duration_s is needed when the reference has no duration")
    dt = config.dt
    horizon = controller_horizon(controller)
    prov = provenance()  # the code that drives the robot, recorded before it moves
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
        shape_reference=shape_ref,
        points_per_segment=pps_ctrl,
        provenance=prov,
        **(meta or {}),
    )
    link = RobotLink(ser, spec.nq, log, stale_s=config.stale_s, stall_s=config.stall_s or config.stale_s)
    link.start()
    rec_t: list[float] = []
    rec_q: list[np.ndarray] = []
    rec_cmd: list[np.ndarray] = []
    rec_ref: list[np.ndarray] = []
    rec_shapes: list[tuple[float, np.ndarray, np.ndarray]] = []
    rec_shape_err: list[tuple[float, float]] = []
    last_shape_t = None
    offset = np.zeros(3)
    ctrl_times: list[float] = []
    state_age: list[float] = []
    sense_to_set: list[float] = []
    hs: Handshake | None = None
    sched: Schedule | None = None
    tracker: _ShapeTracker | None = None
    t_loop0 = t_end = None
    intr = Interrupts().install()
    with SessionEnd(link, intr, "COMPLETED", "run completed") as end:
        to = config.handshake_timeout_s
        hs = handshake(link, spec, to, CommandGuard.max_step_from_rate(config.max_rate, dt), intr, config.strict_limits)
        guard = hs.guard
        if config.shape_feedback or shape_ref is not None:  # the task needs the measured shape
            sh0, pps_in, stride = require_shape(link, spec, config.shape_timeout_s, hs.t_reset, pps_ctrl)
            tracker = _ShapeTracker(link, spec, pps_in, stride, max_gap_s=config.stale_s)
            log.event("shape_sensor", points=int(sh0.points.shape[0]), points_per_segment=pps_in, stride=stride)
        controller.reset()
        # ------------------------------------------------------------ loop
        link.arm()
        t_loop0 = log.now()
        log.event("start", t=t_loop0, q0=hs.state.q)
        sched = Schedule(link, dt, t_loop0)
        while True:
            t_start = sched.wait(intr)
            if t_start is None:
                break
            rel = t_start - t_loop0
            if rel >= duration:
                break
            st = link.latest_state()
            assert st is not None
            tip_ref = np.asarray(ref(rel + dt * np.arange(1, horizon + 1)), dtype=float)
            sh = link.latest_shape()
            shape_tip = sh[1][-1] if (sh is not None and t_start - sh[0] <= config.stale_s) else None
            extra: dict[str, Any] = {}
            # sh is not None whenever shape_tip is (hence the ignores)
            if shape_tip is not None and sh[0] != last_shape_t:  # type: ignore[index]  # a new SHAPE: score it at its own time
                last_shape_t = sh[0]  # type: ignore[index]
                rel_sh = sh[0] - t_loop0  # type: ignore[index]
                tip_at = np.asarray(ref(rel_sh), dtype=float)
                rec_shapes.append((rel_sh, shape_tip, tip_at))
                extra["shape_fresh"] = True
                extra["shape_tip_err_mm"] = round(float(np.linalg.norm(shape_tip - tip_at)) * 1e3, 4)
            if tracker is not None:
                got = tracker.fresh(t_start, config.stale_s)
                if got is not None and got[1] is not None:
                    pts = tracker.points(got[0])
                    if shape_ref is not None:
                        e_sh = float(np.linalg.norm(pts - shape_ref, axis=-1).mean())
                        rec_shape_err.append((got[0].t_rx - t_loop0, e_sh))
                        extra["shape_err_mm"] = round(e_sh * 1e3, 4)
                    if sensing is not None and config.shape_feedback:
                        sensing.observe_shape(np.clip(got[1], spec.q_min, spec.q_max), pts)
                        tracker.n_observed += 1
                        extra["shape_observed_t_ms"] = got[0].t_ms
            if config.tip_feedback and shape_tip is not None:
                q_in = np.clip(st.q, spec.q_min, spec.q_max)
                seen = shape_tip - model_tip(spec, q_in)
                offset = offset + config.tip_feedback_gain * (seen - offset)
                norm = float(np.linalg.norm(offset))
                if norm > config.tip_feedback_max:
                    offset *= config.tip_feedback_max / norm
                tip_ref = tip_ref - offset
            tc = time.perf_counter()
            try:
                # sensor noise may put a measurement a hair outside the limits; controllers
                # expect q inside them (the raw measurement is what the log keeps)
                u = controller.step(np.clip(st.q, spec.q_min, spec.q_max), tip_ref, shape_ref=shape_ref, obstacles=None)
            except Exception as exc:  # a controller bug must still stop the robot
                link.stop("CONTROLLER", f"controller raised {type(exc).__name__}: {exc}")
                break
            ctrl_times.append(time.perf_counter() - tc)
            try:
                cmd = guard(u)
            except UnsafeCommand as exc:
                link.stop("UNSAFE", f"unsafe controller output never sent: {exc}")
                break
            set_seq = link.send_set(cmd)
            if set_seq is None:
                break
            t_sent = log.now()
            state_age.append(t_start - st.t_rx)
            sense_to_set.append(t_sent - st.t_rx)
            rec_t.append(rel)
            rec_q.append(st.q)
            rec_cmd.append(cmd)
            rec_ref.append(np.asarray(ref(rel), dtype=float))
            if shape_tip is not None:
                extra.update(shape_t=round(sh[0] - t_loop0, 6), shape_tip=shape_tip)  # type: ignore[index]
            if config.tip_feedback:
                extra["offset"] = offset
            if shape_ref is not None:
                extra["shape_ref"] = shape_ref
            log.event(
                "cycle",
                t=t_sent,
                k=sched.k,
                t_cycle=round(rel, 6),
                state_seq=st.seq,
                set_seq=set_seq,
                q=st.q,
                ref=rec_ref[-1],
                ctrl_ms=round(ctrl_times[-1] * 1e3, 4),
                **extra,
            )
            sched.advance()
        t_end = log.now()
    reason, message, info = end.reason, end.message, end.info
    assert info is not None  # SessionEnd() always stops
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
        "firmware": hs.hello.firmware if hs else None,
        "cycles": cycles,
        "elapsed_s": elapsed,
        "loop_rate_hz": (cycles / elapsed) if elapsed > 0 else 0.0,
        "target_rate_hz": config.rate_hz,
        "overruns": sched.overruns if sched else 0,
        "period_ms": _pct(sched.periods if sched else []),
        "controller_ms": _pct(ctrl_times),
        "ack_rtt_ms": _pct(link.rtts),
        "state_age_ms": _pct(state_age),
        "sense_to_set_ms": _pct(sense_to_set),
        "state_extra_delay_ms": _pct(link.state_delays),
        "link": link.counters(),
        "guard": hs.guard.counters() if hs else {},
        "stop_acked": end.acked,
        "stop_t_s": info.t,
        "faults": [list(f) for f in link.faults],
        "naks": [list(n) for n in link.naks],
    }
    if tracker is not None:
        stats["shape_observed"] = tracker.n_observed
        stats["shape_unpaired"] = tracker.n_unpaired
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
        if rec_shape_err:
            e = np.array(rec_shape_err)
            stats.update(shape_error_stats(e[:, 0], e[:, 1], config.settle_s))
    stats["provenance"] = prov
    code = EXIT_CODES[reason]
    log.event("end", stop_reason=reason, message=message, exit_code=code, summary=stats)
    logger.info("run-robot stopped: %s (%s), exit code %d", reason, message, code)
    log.close()
    return RunResult(reason, message, code, stats, t_arr, q_arr, cmd_arr, ref_arr)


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
    reference: TipReference | Callable[[ArrayLike], np.ndarray] | None,
    config: RunConfig,
    baud: int = P.DEFAULT_BAUD,
    log_path: str | os.PathLike[str] | None = None,
    controller_options: dict[str, Any] | None = None,
    model_path: str | os.PathLike[str] | None = None,
    shape_reference_path: str | os.PathLike[str] | None = None,
) -> tuple[RunResult, Path | None]:
    """Build the controller by name (planning with the learned model of ``model_path`` and with
    whole-shape feedback when ``config.shape_feedback``), load the shape reference CSV, and
    :func:`run_on_port`; write the summary next to the log (``<log>.summary.json``, atomically).
    ``reference`` None: hold the shape reference's tip for ``config.duration_s``.  Every bad
    input is a ValueError before anything is sent.  Returns the result and the summary path."""
    model = load_model(model_path, spec) if model_path is not None else None
    ctrl = make_controller(controller_name, spec, config.dt, controller_options, model, config.shape_feedback)
    shape_ref = None
    if shape_reference_path is not None:
        pps = controller_points_per_segment(ctrl) or DEFAULT_POINTS_PER_SEGMENT
        shape_ref = load_shape_reference(shape_reference_path, spec, pps)
    if reference is None:
        if shape_ref is None or config.duration_s is None:
            raise ValueError("give a tip reference, or a shape reference and a duration (its tip is held)")
        reference = hold_reference(shape_ref[-1], config.duration_s)
    # one step before the port is opened: a controller's first step builds its caches (a learned
    # model's first torch call, compiled functions) and may take longer than the stall period;
    # run_robot resets the controller before the loop
    tw = time.perf_counter()
    horizon = controller_horizon(ctrl)
    try:
        ctrl.step(spec.zero(), _ref_fn(reference)(config.dt * np.arange(1, horizon + 1)), shape_ref, None)
    except Exception as exc:  # nothing was sent yet: a usage error
        raise ValueError(
            f"the controller failed its first step ({type(exc).__name__}: {exc}); nothing was sent"
        ) from None
    meta: dict[str, Any] = {"controller_name": controller_name, "controller_options": controller_options or {}}
    meta["warm_up_ms"] = round((time.perf_counter() - tw) * 1e3, 3)
    if model_path is not None:
        meta["model"] = {"path": str(model_path), "info": getattr(model, "info", {})}
    if shape_reference_path is not None:
        meta["shape_reference_path"] = str(shape_reference_path)
    res = run_on_port(
        port, spec, ctrl, reference, config, baud=baud, log_path=log_path, meta=meta, shape_reference=shape_ref
    )
    summary_path = None
    if log_path is not None:
        summary_path = Path(str(log_path) + ".summary.json")
        write_json_atomic(summary_path, res.summary())
    return res, summary_path
