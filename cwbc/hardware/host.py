"""The safety host every session on a robot runs on (``cwbc run-robot``, ``cwbc collect-dataset``).

One implementation of what must be the same whatever the session does with the robot:

* :func:`handshake` -- ``HELLO`` (protocol 1, ``nq`` actuators of the robot description), ``RESET``
  (starting a session is the operator's clearance to move), the first ``STATE`` inside the limits,
  the :class:`~cwbc.hardware.safety.CommandGuard` built from it; refusals raise :class:`Refuse`;
* :func:`require_shape` -- a ``SHAPE`` frame within the timeout, with a point count that fits the
  robot description (a robot without a shape sensor is refused before anything moves);
* :class:`Schedule` -- cycles at ``t0 + k dt``; a cycle more than one period late is an overrun
  and the schedule skips ahead instead of bursting;
* :func:`finish` -- ``STOP`` on every exit (normal end, refusal, Ctrl-C, a monitor's stop), the
  wait for ``ACK,STOP``, the monitors disarmed and the port closed;
* :class:`Interrupts` -- Ctrl-C / SIGTERM deferred to safe points;
* :data:`EXIT_CODES` -- the exit status for every way a session ends.

The monitors themselves (stale telemetry, stalled loop, NAK, FAULT, link errors -> ``STOP`` at
once, from the reader thread) are :class:`~cwbc.hardware.link.RobotLink`'s.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass
from types import FrameType
from typing import Any

import numpy as np

from ..robot import RobotSpec
from . import protocol as P
from .link import LinkError, RobotLink, ShapeSample, StateSample, StopInfo
from .safety import CommandGuard

__all__ = [
    "EXIT_CODES",
    "Refuse",
    "Interrupts",
    "Handshake",
    "handshake",
    "require_shape",
    "shape_resampler",
    "Schedule",
    "finish",
    "SessionEnd",
]

#: Exit status of ``cwbc run-robot`` and ``cwbc collect-dataset`` for every way a session can end.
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


class Refuse(Exception):
    """The session refuses to start (exit ``HANDSHAKE``); the message says why."""


class Interrupts:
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

    def install(self) -> Interrupts:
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


@dataclass(frozen=True)
class Handshake:
    """What the handshake established: the robot's ``hello``, the first ``state`` after RESET,
    the host time of the RESET acknowledgement and the command ``guard``."""

    hello: P.HelloReply
    state: StateSample
    t_reset: float
    guard: CommandGuard


def handshake(
    link: RobotLink,
    spec: RobotSpec,
    timeout: float,
    max_step: float | np.ndarray,
    intr: Interrupts,
    strict_limits: bool = False,
) -> Handshake:
    """HELLO, RESET and the first STATE (each within ``timeout`` s); :class:`Refuse` unless the
    robot speaks protocol 1 with ``spec.nq`` actuators and its first STATE is inside the limits.
    ``max_step``: the guard's per-cycle rate limit (m)."""
    log = link.log
    try:
        hello = link.hello(timeout=timeout)
    except LinkError as exc:
        raise Refuse(str(exc)) from None
    intr.check()
    log.event("hello", version=hello.version, n_actuators=hello.n_actuators, firmware=hello.firmware)
    if hello.version != P.PROTOCOL_VERSION:
        raise Refuse(f"robot speaks protocol version {hello.version}; this host speaks {P.PROTOCOL_VERSION}")
    if hello.n_actuators != spec.nq:
        raise Refuse(
            f"robot '{hello.firmware}' reports {hello.n_actuators} actuators but the robot description "
            f"'{spec.name}' has nq = {spec.nq} ({spec.n_segments} segments x 3); refusing to start -- "
            "pass the matching --robot file"
        )
    # RESET is idempotent (it clears a latched STOP/FAULT and holds the measured position), so
    # it is sent again when its ACK is lost on a noisy link, as HELLO is
    if not link.request(P.Reset(), "RESET", timeout, tries=3):
        raise Refuse(f"robot did not acknowledge RESET within {timeout:g} s (3 tries)")
    t_reset = log.now()
    intr.check()
    st = link.wait_state(timeout, newer_than=t_reset)
    intr.check()
    if st is None:
        raise Refuse(f"no STATE with {spec.nq} values within {timeout:g} s after RESET")
    late = [f for f in link.faults if f[0] >= t_reset]
    if late:
        raise Refuse(f"robot reported FAULT {late[-1][1]}: {late[-1][2]} right after RESET; refusing to start")
    try:
        guard = CommandGuard(spec, max_step, st.q, strict=strict_limits)
    except ValueError as exc:
        raise Refuse(str(exc)) from None
    return Handshake(hello, st, t_reset, guard)


def shape_resampler(n_points: int, spec: RobotSpec, points_per_segment: int | None) -> tuple[int, int]:
    """Check a SHAPE frame's point count against the robot description: returns ``(pps_in,
    stride)`` such that ``points.reshape(n_segments, pps_in, 3)[:, stride - 1 :: stride]`` is the
    backbone at ``points_per_segment`` points per segment (stride 1 when that is None).

    The frames' sampling is exact subsampling only: the sensor's points per segment must be a
    multiple of the wanted ones (any other resampling would interpolate along chords and add an
    error of its own).  ValueError says what does not fit."""
    nseg = spec.n_segments
    if n_points < nseg or n_points % nseg:
        raise ValueError(
            f"SHAPE frames carry {n_points} points, which is not a whole number of points per segment "
            f"for robot {spec.name!r} ({nseg} segments, base excluded, tip last); is this the right "
            "--robot file?"
        )
    pps_in = n_points // nseg
    if points_per_segment is None or points_per_segment == pps_in:
        return pps_in, 1
    if pps_in % points_per_segment:
        raise ValueError(
            f"SHAPE frames carry {pps_in} points per segment ({n_points} points, {nseg} segments) but "
            f"{points_per_segment} per segment are wanted; exact resampling needs a divisor of "
            f"{pps_in} (e.g. --controller-option points_per_segment={pps_in})"
        )
    return pps_in, pps_in // points_per_segment


def resample(points: np.ndarray, spec: RobotSpec, pps_in: int, stride: int) -> np.ndarray:
    """The measured backbone ``points (n_segments * pps_in, 3)`` at every ``stride``-th point of
    each segment (see :func:`shape_resampler`)."""
    if stride == 1:
        return points
    out: np.ndarray = points.reshape(spec.n_segments, pps_in, 3)[:, stride - 1 :: stride].reshape(-1, 3)
    return out


def require_shape(
    link: RobotLink,
    spec: RobotSpec,
    timeout: float,
    newer_than: float,
    points_per_segment: int | None = None,
) -> tuple[ShapeSample, int, int]:
    """Wait ``timeout`` s for a SHAPE frame; :class:`Refuse` when none comes (the robot has no
    shape sensor, or does not send it) or its point count does not fit (:func:`shape_resampler`).
    Returns the frame, the sensor's points per segment and the stride to ``points_per_segment``."""
    sh = link.wait_shape(timeout, newer_than=newer_than)
    if sh is None:
        raise Refuse(
            f"no SHAPE frame within {timeout:g} s: the robot sends no shape measurement (a robot without "
            "a shape sensor cannot be used for this; `cwbc emulate-robot` sends SHAPE with --shape-hz > 0 "
            "or --plant cosserat)"
        )
    try:
        pps_in, stride = shape_resampler(sh.points.shape[0], spec, points_per_segment)
    except ValueError as exc:
        raise Refuse(str(exc)) from None
    return sh, pps_in, stride


class Schedule:
    """Cycle start times ``t0 + k dt`` on the log clock.  :meth:`wait` sleeps until the next one
    (returns False when the link stopped meanwhile); a cycle that starts more than one period late
    counts as an overrun and the schedule skips ahead (no burst of late cycles)."""

    def __init__(self, link: RobotLink, dt: float, t0: float) -> None:
        self.link = link
        self.dt = float(dt)
        self.t0 = float(t0)
        self.k = 0
        self.overruns = 0
        self.periods: list[float] = []
        self._last: float | None = None

    def wait(self, intr: Interrupts) -> float | None:
        """Wait for cycle ``k``; returns its start (log clock) or None when the link stopped."""
        link = self.link
        t_sched = self.t0 + self.k * self.dt
        wait = t_sched - link.log.now()
        if wait > 0 and link.stopped.wait(wait):
            return None
        intr.check()
        if link.stopped.is_set():
            return None
        t_start = link.log.now()
        if self._last is not None:
            self.periods.append(t_start - self._last)
        self._last = t_start
        if t_start - t_sched > self.dt:
            self.overruns += 1
            self.k = int((t_start - self.t0) / self.dt)  # skip ahead, do not burst
        return t_start

    def advance(self) -> None:
        self.k += 1


def finish(link: RobotLink, reason: str, message: str, intr: Interrupts) -> tuple[StopInfo, bool]:
    """STOP (unless a monitor sent it already, whose reason then stands), wait for ``ACK,STOP``
    (resending twice), disarm, close the port and restore the signal handlers.  Returns why the
    session stopped and whether the robot acknowledged."""
    try:
        if link.stop_info is None:
            link.stop(reason, message)
        info = link.stop_info
        assert info is not None
        acked = link.wait_stop_ack(0.3)
    finally:
        link.disarm()
        link.close()
        intr.restore()
    return info, acked


class SessionEnd:
    """``with SessionEnd(link, intr, "COMPLETED", "run completed") as end:`` around a session's
    handshake and loop (``reason`` / ``message``: how it ends when the body finishes).  A
    :class:`Refuse` ends it as ``HANDSHAKE`` and Ctrl-C as ``INTERRUPTED`` (neither propagates;
    any other exception does); however it ends, :func:`finish` stops the robot, and then
    ``end.reason`` / ``end.message`` are the reason that stands (a monitor's STOP wins),
    ``end.info`` that STOP and ``end.acked`` whether the robot acknowledged it."""

    def __init__(self, link: RobotLink, intr: Interrupts, reason: str, message: str) -> None:
        self.link, self.intr = link, intr
        self.reason, self.message = reason, message
        self.info: StopInfo | None = None
        self.acked = False

    def __enter__(self) -> SessionEnd:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> bool:
        # a class, not contextlib.contextmanager, so that the type checker knows the body may
        # end early without an exception (its names may be unbound or still None afterwards)
        handled = exc_type is not None and issubclass(exc_type, (Refuse, KeyboardInterrupt))
        if exc_type is not None and issubclass(exc_type, Refuse):
            self.reason, self.message = "HANDSHAKE", str(exc)
        elif exc_type is not None and issubclass(exc_type, KeyboardInterrupt):
            self.reason, self.message = "INTERRUPTED", "interrupted by the user (Ctrl-C)"
        self.info, self.acked = finish(self.link, self.reason, self.message, self.intr)
        self.reason, self.message = self.info.reason, self.info.message
        return handled
