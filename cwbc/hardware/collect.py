"""Record a backbone dataset on the robot: quasi-static excitation, SHAPE paired with STATE.

:func:`collect_dataset` drives the robot through a smooth random excitation and keeps every
``SHAPE`` frame that belongs to the actuation measured at the same robot time; the result is the
dataset format ``cwbc train-residual`` reads (:mod:`cwbc.learn.dataset`).  It runs on the same
safety host as ``cwbc run-robot`` (:mod:`cwbc.hardware.host`: handshake, guard, watchdog, STOP on
stale telemetry, NAK, FAULT, link errors and Ctrl-C, the same exit codes).

Excitation (seeded): waypoints of a random walk inside the actuation box -- the limits shrunk
by ``margin`` (a fraction of each actuator's range) at both ends; each move changes every entry
by at most ``step`` of its range, reflected at the box's faces, so in the long run the walk
covers the whole box.  A move follows a half-cosine from one waypoint to the next, timed so that
no entry moves faster than ``0.9 max_rate`` (the guard's per-cycle rate limit stays inactive);
then the setpoint dwells at the waypoint for ``dwell_s``.

Quasi-static, how it is ensured: a SHAPE frame is kept only when the measured actuation (the
STATE frames, which already include the actuator lag) stayed within ``steady_tol`` of its value
at the frame's robot time for the ``settle_s`` before it -- several time constants of the
actuator and of the body's settling, so the measured shape is the equilibrium of the measured
actuation, not a body still in motion.  Frames taken while moving are dropped and counted
(``dropped.moving``).  Pairing: the actuation at the frame's ``t_ms`` is interpolated between the
two STATE frames around it (at most ``max_gap_s`` apart, else ``dropped.unpaired``).

Refusals before anything moves (exit ``HANDSHAKE``): no SHAPE within ``shape_timeout_s`` (a robot
without a shape sensor), or a SHAPE point count that does not fit the robot description.  On
Ctrl-C, a fault or a link that closes, what was kept so far is returned (and written by
:func:`collect_on_port`, atomically) with ``meta.complete = false``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import bounded, validate_fields
from ..experiment import ProgressCallback, provenance
from ..robot import RobotSpec
from . import protocol as P
from .host import EXIT_CODES, Handshake, Interrupts, Refuse, Schedule, SessionEnd, handshake, require_shape
from .link import LinkError, RobotLink, RunLog, ShapeSample, StateSample, interpolate_actuation, open_port
from .safety import CommandGuard

logger = logging.getLogger(__name__)

__all__ = ["CollectConfig", "CollectResult", "Excitation", "collect_dataset", "collect_on_port", "COVERAGE_BINS"]

#: Bins per actuator range for the coverage figure (fraction of bins holding a kept sample).
COVERAGE_BINS = 10


@dataclass(frozen=True)
class CollectConfig:
    """Settings of one collection (SI units).

    duration_s : how long to collect (s).  rate_hz : setpoint rate (Hz).  max_rate : largest
    actuation speed of any entry (m/s).  margin : fraction of each actuator's range kept clear of
    either limit, in [0, 0.45].  step : largest change of an entry per move, fraction of its
    range, in (0, 1].  dwell_s : time at each waypoint (s).  settle_s : the measured actuation
    must have been steady this long before a SHAPE counts (s).  steady_tol : how steady (m, any
    entry).  max_gap_s : widest STATE gap a SHAPE is interpolated across (s).  seed : the
    excitation's random stream.  stale_s, handshake_timeout_s, shape_timeout_s : as in
    :class:`cwbc.hardware.runner.RunConfig`.  points_per_segment : the sensor's sampling, when
    known (None: any whole number of points per segment).
    """

    duration_s: float = bounded(60.0, gt=0, le=1e7, unit="s")
    rate_hz: float = bounded(50.0, gt=0, le=1e4, unit="Hz")
    max_rate: float = bounded(0.02, gt=0, le=10, unit="m/s")
    margin: float = bounded(0.05, ge=0, le=0.45, unit="(fraction of each range)")
    step: float = bounded(0.3, gt=0, le=1, unit="(fraction of each range)")
    dwell_s: float = bounded(0.4, ge=0, le=1e4, unit="s")
    settle_s: float = bounded(0.15, ge=0, le=1e4, unit="s")
    steady_tol: float = bounded(5e-5, gt=0, le=0.01, unit="m")
    max_gap_s: float = bounded(0.05, gt=0, le=10, unit="s")
    seed: int = bounded(0, ge=0, integer=True)
    stale_s: float = bounded(0.2, gt=0, le=60, unit="s")
    handshake_timeout_s: float = bounded(2.0, gt=0, le=600, unit="s")
    shape_timeout_s: float = bounded(2.0, gt=0, le=600, unit="s")
    points_per_segment: int | None = bounded(None, ge=1, integer=True, optional=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if 1.0 / self.rate_hz >= self.stale_s:
            raise ValueError(f"the period 1/rate_hz = {1 / self.rate_hz:g} s must be shorter than stale_s")
        if self.dwell_s < self.settle_s:
            raise ValueError(
                f"dwell_s = {self.dwell_s:g} s is shorter than settle_s = {self.settle_s:g} s: no SHAPE frame "
                "could ever count as steady"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Excitation:
    """The setpoint over time (see the module docstring): ``setpoint(t) -> (nq,)`` for
    non-decreasing ``t`` (s from the start); ``waypoints`` counts the waypoints reached so far."""

    def __init__(self, spec: RobotSpec, config: CollectConfig, q0: np.ndarray) -> None:
        rng_range = spec.q_max - spec.q_min
        self.lo = spec.q_min + config.margin * rng_range
        self.hi = spec.q_max - config.margin * rng_range
        self.step = config.step * rng_range
        self.speed = 0.9 * config.max_rate
        self.dwell = config.dwell_s
        self.rng = np.random.default_rng(int(config.seed))
        self.waypoints = 0
        start = np.asarray(q0, dtype=float)
        self._seg: tuple[float, float, np.ndarray, np.ndarray] = (0.0, 0.0, start, start)
        self._new_segment(0.0, start, np.clip(start, self.lo, self.hi))  # first into the box

    def _reflect(self, x: np.ndarray) -> np.ndarray:
        w = self.hi - self.lo
        y = np.mod(x - self.lo, 2 * w)
        out: np.ndarray = self.lo + np.where(y > w, 2 * w - y, y)
        return out

    def _new_segment(self, t0: float, a: np.ndarray, b: np.ndarray) -> None:
        t_move = float(np.max(0.5 * math.pi * np.abs(b - a) / self.speed))
        self._seg = (t0, t_move, a, b)

    def setpoint(self, t: float) -> np.ndarray:
        t0, t_move, a, b = self._seg
        while t >= t0 + t_move + self.dwell:  # next waypoint
            self.waypoints += 1
            nxt = self._reflect(b + self.rng.uniform(-1.0, 1.0, b.shape) * self.step)
            self._new_segment(t0 + t_move + self.dwell, b, nxt)
            t0, t_move, a, b = self._seg
        if t >= t0 + t_move or t_move == 0.0:
            return b.copy()
        s = 0.5 * (1.0 - math.cos(math.pi * (t - t0) / t_move))
        out: np.ndarray = a + s * (b - a)
        return out


@dataclass
class CollectResult:
    """What a collection ended with.  ``q (N, nq)`` and ``backbone (N, m, 3)`` are the kept
    samples; ``meta`` is the dataset's meta record; ``path`` the file written (or None)."""

    stop_reason: str
    message: str
    exit_code: int
    q: np.ndarray
    backbone: np.ndarray
    points_per_segment: int
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_kept(self) -> int:
        return int(self.q.shape[0])

    @property
    def complete(self) -> bool:
        return self.stop_reason == "COMPLETED"


def coverage(spec: RobotSpec, q: np.ndarray) -> dict[str, dict[str, float | None]]:
    """Per actuator: the kept samples' lowest and highest value (m), the fraction of the range
    between them (``span``) and the fraction of :data:`COVERAGE_BINS` equal bins of the range
    that hold a sample (``bins``)."""
    out: dict[str, dict[str, float | None]] = {}
    for j, label in enumerate(spec.q_labels()):
        lo, hi = float(spec.q_min[j]), float(spec.q_max[j])
        if q.shape[0] == 0:
            out[label] = {"min": None, "max": None, "span": 0.0, "bins": 0.0}
            continue
        x = q[:, j]
        idx = np.clip(((x - lo) / (hi - lo) * COVERAGE_BINS).astype(int), 0, COVERAGE_BINS - 1)
        out[label] = {
            "min": float(x.min()),
            "max": float(x.max()),
            "span": float((x.max() - x.min()) / (hi - lo)),
            "bins": float(np.unique(idx).size / COVERAGE_BINS),
        }
    return out


class _Pairer:
    """Keeps the SHAPE frames of the loop that are steady and paired (module docstring)."""

    def __init__(self, spec: RobotSpec, config: CollectConfig, m: int) -> None:
        self.spec, self.config, self.m = spec, config, m
        self.q: list[np.ndarray] = []
        self.bb: list[np.ndarray] = []
        self.dropped = {"moving": 0, "unpaired": 0, "bad": 0, "outside_limits": 0}

    def offer(self, sh: ShapeSample, hist: list[StateSample]) -> bool | None:
        """Keep or drop ``sh``; None when no STATE after it is in hand yet (ask again later)."""
        cfg = self.config
        if sh.points.shape != (self.m, 3) or not np.all(np.isfinite(sh.points)):
            self.dropped["bad"] += 1
            return False
        if not hist or hist[-1].t_ms < sh.t_ms:
            return None
        q = interpolate_actuation(hist, sh.t_ms, cfg.max_gap_s)
        if q is None:
            self.dropped["unpaired"] += 1
            return False
        t_from = sh.t_ms - cfg.settle_s * 1e3
        window = [st.q for st in hist if t_from <= st.t_ms <= sh.t_ms]
        covered = hist[0].t_ms <= t_from and len(window) >= 1
        if not covered or np.max(np.abs(np.asarray(window) - q)) > cfg.steady_tol:
            self.dropped["moving"] += 1
            return False
        if np.any(q < self.spec.q_min) or np.any(q > self.spec.q_max):
            self.dropped["outside_limits"] += 1  # sensor noise at a limit: not a valid sample
            return False
        self.q.append(q)
        self.bb.append(sh.points.copy())
        return True


def collect_dataset(
    ser: Any,
    spec: RobotSpec,
    config: CollectConfig,
    log: RunLog | None = None,
    progress: ProgressCallback | None = None,
    meta: dict[str, Any] | None = None,
) -> CollectResult:
    """Collect on an open pyserial port ``ser`` (see the module docstring); never raises for what
    happens on the robot: every ending is a :class:`CollectResult` with its stop reason.
    ``progress(done_cycles, total_cycles, "collect-dataset", info)`` is called about twice a
    second."""
    log = log or RunLog(None)
    dt = config.dt
    # the code that runs the collection, recorded now: the checkout may change during a long one
    prov = provenance()
    log.event(
        "header",
        kind="collect-dataset",
        version=1,
        robot_toml=spec.to_toml_string(),
        config=config.to_dict(),
        **(meta or {}),
    )
    link = RobotLink(ser, spec.nq, log, stale_s=config.stale_s, stall_s=config.stale_s)
    link.start()
    hs: Handshake | None = None
    pairer: _Pairer | None = None
    exc_: Excitation | None = None
    pps = config.points_per_segment or 0
    pending: list[ShapeSample] = []
    t_loop0 = t_end = None
    intr = Interrupts().install()
    total = int(round(config.duration_s / dt))
    with SessionEnd(link, intr, "COMPLETED", "collection completed") as end:
        max_step = CommandGuard.max_step_from_rate(config.max_rate, dt)
        hs = handshake(link, spec, config.handshake_timeout_s, max_step, intr)
        sh0, pps, _ = require_shape(link, spec, config.shape_timeout_s, hs.t_reset, None)
        if config.points_per_segment is not None and pps != config.points_per_segment:
            raise Refuse(
                f"SHAPE frames carry {pps} points per segment ({sh0.points.shape[0]} points, {spec.n_segments} "
                f"segments) but the robot's sensor was given as {config.points_per_segment} per segment"
            )
        log.event("shape_sensor", points=int(sh0.points.shape[0]), points_per_segment=pps)
        pairer = _Pairer(spec, config, spec.n_segments * pps)
        exc_ = Excitation(spec, config, hs.state.q)
        link.arm()
        t_loop0 = log.now()
        link.shape_sink = []  # from now on every SHAPE frame is a candidate
        log.event("start", t=t_loop0, q0=hs.state.q)
        sched = Schedule(link, dt, t_loop0)
        next_report = 0.0
        if progress is not None:
            progress(0, total, "collect-dataset", "")
        while True:
            t_start = sched.wait(intr)
            if t_start is None:
                break
            rel = t_start - t_loop0
            if rel >= config.duration_s:
                break
            if link.send_set(hs.guard(exc_.setpoint(rel))) is None:
                break
            got, hist = link.drain_shapes()
            pending.extend(got)
            pending = [sh for sh in pending if pairer.offer(sh, hist) is None]
            if progress is not None and rel >= next_report:
                next_report = rel + 0.5
                progress(min(sched.k, total), total, "collect-dataset", f"{len(pairer.q)} kept")
            sched.advance()
        t_end = log.now()
    reason, message, acked = end.reason, end.message, end.acked
    if pairer is not None:  # frames that arrived before the STOP and can still be paired
        got, hist = link.drain_shapes()
        for sh in pending + got:
            pairer.offer(sh, hist)
    if t_end is None:
        t_end = log.now()
    elapsed = (t_end - t_loop0) if t_loop0 is not None else 0.0
    q = np.asarray(pairer.q if pairer else [], dtype=float).reshape(-1, spec.nq)
    m = spec.n_segments * max(pps, 1)
    bb = np.asarray(pairer.bb if pairer else [], dtype=float).reshape(-1, m, 3)
    if progress is not None and pairer is not None:
        progress(total, total, "collect-dataset", f"{q.shape[0]} kept")
    record: dict[str, Any] = {
        "generator": "cwbc collect-dataset",
        "plant": "robot",
        "firmware": hs.hello.firmware if hs else None,
        "complete": reason == "COMPLETED",
        "stop_reason": reason,
        "message": message,
        "duration_s": elapsed,
        "duration_asked_s": config.duration_s,
        "kept": int(q.shape[0]),
        "dropped": dict(pairer.dropped) if pairer else {},
        "shape_frames": link.n_shapes,
        "waypoints": exc_.waypoints if exc_ else 0,
        "coverage": coverage(spec, q),
        "config": config.to_dict(),
        "seed": int(config.seed),
        "stop_acked": acked,
        "link": link.counters(),
        "provenance": prov,
        **(meta or {}),
    }
    code = EXIT_CODES[reason]
    log.event("end", stop_reason=reason, message=message, exit_code=code, summary=record)
    log.close()
    logger.info("collect-dataset stopped: %s (%s); %d samples kept", reason, message, q.shape[0])
    return CollectResult(reason, message, code, q, bb, max(pps, 1), record)


def write_collected(path: str | os.PathLike[str], spec: RobotSpec, res: CollectResult) -> Path | None:
    """Write the kept samples as a dataset (:func:`cwbc.learn.save_dataset`, atomic; validated by
    :class:`cwbc.learn.BackboneDataset`); None (nothing written) when no sample was kept."""
    if res.n_kept == 0:
        return None
    from ..learn.dataset import BackboneDataset, save_dataset  # torch: only when writing

    ds = BackboneDataset(res.q, res.backbone, res.points_per_segment, spec, spec.to_toml_string(), res.meta)
    save_dataset(path, ds)
    return Path(path)


def collect_on_port(
    port: str,
    spec: RobotSpec,
    config: CollectConfig,
    out: str | os.PathLike[str],
    baud: int = P.DEFAULT_BAUD,
    log_path: str | os.PathLike[str] | None = None,
    progress: ProgressCallback | None = None,
) -> CollectResult:
    """Open ``port``, :func:`collect_dataset` on it and write what was kept to ``out`` (.npz,
    atomically; on an incomplete run too, marked ``meta.complete = false``)."""
    log = RunLog(log_path)
    try:
        ser = open_port(port, baud)
    except LinkError as exc:
        log.event("end", stop_reason="LINK", message=str(exc), exit_code=EXIT_CODES["LINK"])
        log.close()
        return CollectResult("LINK", str(exc), EXIT_CODES["LINK"], np.zeros((0, spec.nq)), np.zeros((0, 0, 3)), 1)
    res = collect_dataset(ser, spec, config, log=log, progress=progress, meta={"port": port, "baud": baud})
    res.path = write_collected(out, spec, res)
    return res
