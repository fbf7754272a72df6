"""Host side of the serial link: port opening, a background reader, the safety monitor, the log.

:class:`RobotLink` owns the port.  A reader thread decodes every incoming frame (bad ones are
dropped and counted), keeps the newest ``STATE`` / ``SHAPE``, measures ``ACK`` round trips and
*reacts by itself*, without waiting for the control loop: on a ``NAK``, a ``FAULT``, stale
telemetry (no valid ``STATE`` for ``stale_s`` once armed, or ``STATE`` frames arriving more
than ``stale_s`` later than the link's usual transit -- a backed-up link) or a stalled loop (no ``SET`` for
``stall_s`` once armed) it sends ``STOP`` at once and records why.  After ``STOP`` no ``SET``
can be written (a lock makes "check stopped, then write" atomic).

:class:`RunLog` is the streaming log: one JSON object per line, flushed line by line so a crash
loses nothing.  Records: ``{"t": s, "tx": frame}`` (sent), ``{"t": s, "rx": frame}`` (received,
valid), ``{"t": s, "bad": text, "why": reason}`` (received, dropped), and
``{"t": s, "event": name, ...}``.  ``t`` is host time in seconds since the log was opened.
"""

from __future__ import annotations

import collections
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import serial

from ..io import JsonLinesFile
from . import protocol as P

__all__ = [
    "open_port",
    "RunLog",
    "RobotLink",
    "LinkError",
    "StopInfo",
    "StateSample",
    "ShapeSample",
    "CLOCK_CREEP",
    "CLOCK_WRAP",
    "RobotClock",
    "HISTORY",
]

#: How fast the telemetry-transit baseline may rise (s per s): 1000 ppm, 20x a crystal's drift.
CLOCK_CREEP = 1e-3
#: STATE frames kept for pairing a SHAPE with the actuation at its robot time (2.5 s at 200 Hz).
HISTORY = 512


class LinkError(RuntimeError):
    """The port could not be opened, or the robot did not answer as protocol v1 requires."""


def open_port(port: str, baud: int = P.DEFAULT_BAUD, timeout: float = 0.005) -> serial.SerialBase:
    """Open a device path (``/dev/ttyACM0``, ``/dev/pts/3``) or any pyserial URL (``loop://``,
    ``socket://127.0.0.1:5555``) as a raw 8N1 serial port; input left over from earlier is
    discarded."""
    if port.startswith("socket://"):  # a read of a burst waits this long for more bytes
        timeout = min(timeout, 0.001)
    try:
        ser = serial.serial_for_url(port, baudrate=int(baud), timeout=timeout, write_timeout=1.0)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise LinkError(f"cannot open port {port!r}: {exc}") from None
    try:
        ser.reset_input_buffer()
    except Exception:  # some URL handlers do not support it
        pass
    return ser


def _is_socket(ser: object) -> bool:
    """True for pyserial's ``socket://`` URL handler."""
    return type(ser).__module__.endswith("protocol_socket")


class RunLog(JsonLinesFile):
    """Append-only JSON-lines log of a run, flushed after every record; thread-safe."""

    def __init__(self, path: str | os.PathLike[str] | None) -> None:
        super().__init__(path)
        self.t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self.t0

    def write(self, record: dict[str, Any]) -> None:
        if self.is_open:
            self.write_line(json.dumps(record, separators=(",", ":"), allow_nan=False, default=_json_default))

    def tx(self, t: float, raw: bytes) -> None:
        self.write({"t": round(t, 6), "tx": raw.rstrip(b"\n").decode("ascii")})

    def rx(self, t: float, raw: bytes) -> None:
        self.write({"t": round(t, 6), "rx": raw.decode("ascii")})

    def bad(self, t: float, raw: bytes, why: str) -> None:
        self.write({"t": round(t, 6), "bad": raw.decode("ascii", errors="backslashreplace"), "why": why})

    def event(self, name: str, t: float | None = None, **data: Any) -> None:
        self.write({"t": round(self.now() if t is None else t, 6), "event": name, **data})


CLOCK_WRAP = 2**32
"""The robot clock ``t_ms`` is an unsigned 32-bit millisecond counter: it wraps after 49.7 days."""


class RobotClock:
    """Unwraps the robot's 32-bit ``t_ms`` into a monotone millisecond count, so that pairing and
    interpolation by robot time (:func:`interpolate_actuation`, dataset collection) keep working
    across a wrap.  A step back by more than half the counter's range is a wrap (add 2**32); a
    smaller step back is a reordered frame (SHAPE and STATE frames interleave) or a robot reset,
    and is passed through unchanged, so the extended time stays the robot's."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._offset = 0

    def extend(self, t_ms: int) -> int:
        """The unwrapped time (ms, may exceed 2**32) of the raw frame time ``t_ms``."""
        if self._last is not None and self._last - t_ms > CLOCK_WRAP // 2:
            self._offset += CLOCK_WRAP
        elif self._last is not None and t_ms - self._last > CLOCK_WRAP // 2:
            # a late frame from before the wrap, arriving after it
            return self._offset - CLOCK_WRAP + t_ms
        self._last = t_ms
        return self._offset + t_ms


def interpolate_actuation(history: list[StateSample], t_ms: int, max_gap_s: float) -> np.ndarray | None:
    """:meth:`RobotLink.actuation_at` on a list of STATE samples (oldest first)."""
    after = None
    for i in range(len(history) - 1, -1, -1):
        st = history[i]
        if st.t_ms == t_ms:
            return st.q
        if st.t_ms < t_ms:
            if after is None or (after.t_ms - st.t_ms) * 1e-3 > max_gap_s:
                return None
            w = (t_ms - st.t_ms) / (after.t_ms - st.t_ms)
            out: np.ndarray = st.q + w * (after.q - st.q)
            return out
        after = st
    return None


def _json_default(o: object) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


@dataclass(frozen=True)
class StopInfo:
    """Why the host stopped the robot: ``reason`` is one of ``STALE``, ``NAK``, ``FAULT``,
    ``STALL``, ``LINK``, ``UNSAFE``, ``CONTROLLER``, ``INTERRUPTED``, ``COMPLETED``, ``HANDSHAKE``."""

    reason: str
    message: str
    t: float


@dataclass(frozen=True)
class StateSample:
    """The newest telemetry: measured actuation ``q (nq,)``, robot ``seq`` and ``t_ms`` (unwrapped
    across the 32-bit wrap, :class:`RobotClock`), and the host time it arrived (s, log clock)."""

    q: np.ndarray
    seq: int
    t_ms: int
    t_rx: float


@dataclass(frozen=True)
class ShapeSample:
    """One SHAPE frame: measured backbone ``points (m, 3)`` (m), the robot time ``t_ms`` it was
    measured at (unwrapped, :class:`RobotClock`), and the host time it arrived (s, log clock)."""

    points: np.ndarray
    t_ms: int
    t_rx: float


class RobotLink:
    """The host end of a protocol-v1 link (see the module docstring).

    Parameters
    ----------
    ser : an open pyserial port (see :func:`open_port`).
    nq : actuators expected in STATE frames (others are dropped as bad shape).
    log : a :class:`RunLog` (or ``RunLog(None)`` to log nothing).
    stale_s : telemetry older than this, once :meth:`arm` was called, stops the robot.
    stall_s : no SET for this long, once armed, stops the robot (a hung controller).
    """

    def __init__(
        self, ser: serial.SerialBase, nq: int, log: RunLog, stale_s: float = 0.2, stall_s: float = 0.2
    ) -> None:
        if not stale_s > 0 or not stall_s > 0:
            raise ValueError(f"stale_s and stall_s must be > 0 s, got {stale_s}, {stall_s}")
        self.ser = ser
        self.nq = int(nq)
        self.log = log
        self.stale_s = float(stale_s)
        self.stall_s = float(stall_s)
        self.reader = P.FrameReader(resync=True)
        self._wlock = threading.Lock()
        self._slock = threading.Lock()
        self._cv = threading.Condition(self._slock)
        self._alive = threading.Event()
        self._thread: threading.Thread | None = None
        self.stopped = threading.Event()  # set once STOP was sent (no SET afterwards)
        self.stop_info: StopInfo | None = None
        self._armed = False
        self._state: StateSample | None = None
        self._shape: ShapeSample | None = None
        #: the newest STATE frames, oldest first (for :meth:`actuation_at`)
        self.state_history: collections.deque[StateSample] = collections.deque(maxlen=HISTORY)
        #: when set to a list, every SHAPE frame is appended to it too (data collection)
        self.shape_sink: list[ShapeSample] | None = None
        self._hello: P.HelloReply | None = None
        self._acks: dict[int | str, float] = {}  # ACK seq (SET, PING) or "STOP" / "RESET" -> receive time
        self._sent_at: dict[int, float] = {}
        self.rtts: list[float] = []
        self.n_states = 0
        self.n_shapes = 0
        self.n_bad_state_shape = 0
        self.n_duplicate_states = 0
        self.n_tx = 0
        self.n_sets = 0
        self.faults: list[tuple[float, str, str]] = []
        self.naks: list[tuple[float, int, str]] = []
        self._last_set = 0.0
        self._seq = 0
        self._stop_acked = threading.Event()
        self._base_transit: float | None = None
        self._base_t = 0.0
        self._last_t_ms = 0
        self._clock = RobotClock()  # STATE and SHAPE times unwrapped across the 32-bit wrap
        #: Extra transit of the newest STATE over the smallest seen (s); see :meth:`_track_delay`.
        self.state_delay = 0.0
        self.state_delays: list[float] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> RobotLink:
        self._alive.set()
        self._thread = threading.Thread(target=self._read_loop, name="cwbc-link-reader", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._alive.clear()
        if self._thread is not None:
            self._thread.join(1.0)
        try:
            self.ser.close()
        except Exception:
            pass

    def arm(self) -> None:
        """Start the stale-telemetry and stalled-loop monitors (call right before the loop)."""
        now = self.log.now()
        with self._slock:
            self._last_set = now
            if self._state is not None and self._state.t_rx < now - self.stale_s:
                # stale already: let the monitor see it at once
                pass
            self._armed = True

    def disarm(self) -> None:
        with self._slock:
            self._armed = False

    # ------------------------------------------------------------------ writing
    def _write(self, raw: bytes) -> float:
        """Write a frame (caller holds ``_wlock``); returns the host time it was written."""
        self.ser.write(raw)
        t = self.log.now()
        self.n_tx += 1
        self.log.tx(t, raw)
        return t

    def next_seq(self) -> int:
        self._seq = (self._seq + 1) % (2**32)
        return self._seq

    def send(self, msg: P.Message) -> float:
        """Send any message except SET (use :meth:`send_set`) and STOP (use :meth:`stop`)."""
        if isinstance(msg, (P.Set, P.Stop)):
            raise ValueError("use send_set() / stop() for SET and STOP")
        raw = P.encode(msg)
        with self._wlock:
            return self._write(raw)

    def send_set(self, values: np.ndarray) -> int | None:
        """Send ``SET`` with already guarded ``values (nq,)``; returns its seq, or None (nothing
        written) when the robot was stopped."""
        seq = self.next_seq()
        raw = P.encode(P.Set(seq, tuple(float(v) for v in values)))
        with self._wlock:
            if self.stopped.is_set():
                return None
            with self._slock:  # before the write: the ACK may be read before write() returns
                self._sent_at[seq] = self.log.now()
                if len(self._sent_at) > 1000:  # unanswered SETs: keep the table bounded
                    for k in list(self._sent_at)[:500]:
                        del self._sent_at[k]
            t = self._write(raw)
            self.n_sets += 1
            with self._slock:
                self._last_set = t
        return seq

    def stop(self, reason: str, message: str) -> bool:
        """Send ``STOP`` (once; later calls only return False) and record why."""
        with self._wlock:
            if self.stopped.is_set():
                return False
            self.stopped.set()
            t = self.log.now()
            self.stop_info = StopInfo(reason, message, t)
            try:
                self._write(P.encode(P.Stop()))
            except Exception as exc:  # the link is gone: nothing else can be done here
                self.log.event("stop_write_failed", error=str(exc))
            self.log.event("stop", reason=reason, message=message)
        with self._cv:
            self._cv.notify_all()
        return True

    def resend_stop(self) -> None:
        """Send STOP again (after :meth:`stop`) -- used while waiting for ``ACK,STOP``."""
        with self._wlock:
            try:
                self._write(P.encode(P.Stop()))
            except Exception:
                pass

    def wait_stop_ack(self, timeout: float, retries: int = 2) -> bool:
        """Wait for ``ACK,STOP``, resending STOP up to ``retries`` times; True when acknowledged."""
        for i in range(retries + 1):
            if self._stop_acked.wait(timeout / (retries + 1)):
                return True
            if i < retries:
                self.resend_stop()
        return self._stop_acked.is_set()

    # ------------------------------------------------------------------ queries
    def latest_state(self) -> StateSample | None:
        with self._slock:
            return self._state

    def latest_shape(self) -> tuple[float, np.ndarray] | None:
        """``(t_rx, points (m, 3))`` of the newest SHAPE, or None."""
        with self._slock:
            return None if self._shape is None else (self._shape.t_rx, self._shape.points)

    def latest_shape_sample(self) -> ShapeSample | None:
        """The newest SHAPE frame with its robot time, or None."""
        with self._slock:
            return self._shape

    def drain_shapes(self) -> tuple[list[ShapeSample], list[StateSample]]:
        """The SHAPE frames gathered in :attr:`shape_sink` since the last call (the sink is
        emptied) and a copy of the STATE history, taken together under the link's lock."""
        with self._slock:
            got = list(self.shape_sink or [])
            if self.shape_sink is not None:
                self.shape_sink.clear()
            return got, list(self.state_history)

    def wait_shape(self, timeout: float, newer_than: float = -1.0) -> ShapeSample | None:
        """The first SHAPE frame that arrives after host time ``newer_than``, within ``timeout`` s."""
        ok = self.wait_for(lambda: self._shape is not None and self._shape.t_rx > newer_than, timeout)
        return self._shape if ok else None

    def actuation_at(self, t_ms: int, max_gap_s: float) -> np.ndarray | None:
        """The measured actuation ``(nq,)`` at robot time ``t_ms``: linear interpolation between
        the two STATE frames around it (their robot times at most ``max_gap_s`` apart), or the
        STATE of exactly that time; None when no STATE on each side is in hand yet (or the gap is
        wider)."""
        with self._slock:
            hist = list(self.state_history)
        return interpolate_actuation(hist, t_ms, max_gap_s)

    def wait_for(self, pred: Callable[[], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def wait_state(self, timeout: float, newer_than: float = -1.0) -> StateSample | None:
        ok = self.wait_for(lambda: self._state is not None and self._state.t_rx > newer_than, timeout)
        return self._state if ok else None

    def hello(self, timeout: float = 2.0, tries: int = 3) -> P.HelloReply:
        """Send HELLO (up to ``tries`` times) and return the robot's reply; LinkError if none."""
        for _ in range(tries):
            self.send(P.Hello())
            if self.wait_for(lambda: self._hello is not None, timeout / tries):
                return self._hello  # type: ignore[return-value]
        raise LinkError(f"no HELLO reply within {timeout:g} s: is a protocol-v1 robot on this port?")

    def request(self, msg: P.Message, key: int | str, timeout: float, tries: int = 1) -> bool:
        """Send ``msg`` and wait for ``ACK,<key>``; True when it came within ``timeout``.  With
        ``tries`` > 1 the message is sent again every ``timeout / tries`` s while no ACK has come
        (for idempotent requests only: a lost or corrupted ACK then costs one retry, not the run);
        an ACK of an earlier try counts."""
        if isinstance(tries, bool) or not isinstance(tries, int) or tries < 1:
            raise ValueError(f"tries must be an integer >= 1, got {tries!r}")
        with self._slock:
            self._acks.pop(key, None)
        for _ in range(tries):
            self.send(msg)
            if self.wait_for(lambda: key in self._acks, timeout / tries):
                return True
        return False

    def ping(self, timeout: float = 0.5) -> float | None:
        """Round-trip time of a PING (s), or None when no ACK came within ``timeout``."""
        seq = self.next_seq()
        t = self.log.now()
        if not self.request(P.Ping(seq), seq, timeout):
            return None
        return self._acks[seq] - t

    # ------------------------------------------------------------------ reader thread
    def _on_frame(self, t: float, raw: bytes, msg: P.Message) -> None:
        self.log.rx(t, raw)
        stop: tuple[str, str] | None = None
        with self._cv:
            if isinstance(msg, P.State):
                if len(msg.values) != self.nq:
                    self.n_bad_state_shape += 1
                    self.log.event("bad_state", t=t, n_values=len(msg.values), expected=self.nq)
                elif (
                    self._state is not None and msg.seq == self._state.seq and msg.t_ms == self._state.t_ms % CLOCK_WRAP
                ):
                    self.n_duplicate_states += 1  # a repeated frame is not fresh telemetry
                else:
                    t_ms = self._clock.extend(msg.t_ms)
                    self._state = StateSample(np.asarray(msg.values, dtype=float), msg.seq, t_ms, t)
                    self.state_history.append(self._state)
                    self.n_states += 1
                    self._track_delay(t, t_ms)
            elif isinstance(msg, P.Shape):
                t_ms = self._clock.extend(msg.t_ms)
                self._shape = ShapeSample(np.asarray(msg.values, dtype=float).reshape(-1, 3), t_ms, t)
                self.n_shapes += 1
                if self.shape_sink is not None:
                    self.shape_sink.append(self._shape)
            elif isinstance(msg, P.Ack):
                self._acks[msg.seq] = t
                if len(self._acks) > 64:
                    for k in list(self._acks)[:32]:
                        del self._acks[k]
                if msg.seq == "STOP":
                    self._stop_acked.set()
                sent = self._sent_at.pop(msg.seq, None) if isinstance(msg.seq, int) else None
                if sent is not None:
                    self.rtts.append(t - sent)
            elif isinstance(msg, P.Nak):
                self.naks.append((t, msg.seq, msg.reason))
                self._sent_at.pop(msg.seq, None)
                stop = ("NAK", f"robot refused SET {msg.seq}: NAK {msg.reason}")
            elif isinstance(msg, P.Fault):
                self.faults.append((t, msg.code, msg.text))
                stop = ("FAULT", f"robot reported FAULT {msg.code}: {msg.text}")
            elif isinstance(msg, P.HelloReply):
                self._hello = msg
            else:  # host-to-robot messages coming back (e.g. loop://): not acted on
                self.log.event("unexpected", t=t, frame=raw.decode("ascii"))
            self._cv.notify_all()
        if stop is not None and self._armed:
            self.stop(*stop)

    def _track_delay(self, t_rx: float, t_ms: int) -> None:
        """Telemetry that arrives on time but *late* is stale too (a link backlog): compare each
        STATE's transit ``t_rx - t_ms`` with the smallest transit seen.  That baseline may creep
        up by :data:`CLOCK_CREEP` s per s so robot/host clock drift (ppm) never accumulates into
        a false alarm; a backlog growing faster than that is caught."""
        transit = t_rx - t_ms * 1e-3
        if self._base_transit is None or t_ms < self._last_t_ms:  # first, or robot clock wrapped/reset
            self._base_transit = transit
        else:
            creep = CLOCK_CREEP * max(0.0, t_rx - self._base_t)
            self._base_transit = min(transit, self._base_transit + creep)
        self._base_t = t_rx
        self._last_t_ms = t_ms
        self.state_delay = transit - self._base_transit
        self.state_delays.append(self.state_delay)
        if len(self.state_delays) > 100000:
            del self.state_delays[:50000]

    def _check_monitors(self, now: float) -> None:
        if not self._armed or self.stopped.is_set():
            return
        st = self._state
        last_state = st.t_rx if st is not None else -1e9
        if now - last_state > self.stale_s:
            age = "no STATE at all" if st is None else f"last STATE {1000 * (now - last_state):.0f} ms ago"
            self.stop("STALE", f"telemetry stale: {age} (stale period {1000 * self.stale_s:.0f} ms)")
        elif (now - last_state) + self.state_delay > self.stale_s:
            self.stop(
                "STALE",
                f"telemetry stale: STATE frames arrive {1000 * self.state_delay:.0f} ms later than the link's "
                f"usual transit (stale period {1000 * self.stale_s:.0f} ms); is the link backed up (baud rate "
                "too low for the telemetry rate)?",
            )
        elif now - self._last_set > self.stall_s:
            self.stop(
                "STALL",
                f"control loop stalled: no SET for {1000 * (now - self._last_set):.0f} ms "
                f"(limit {1000 * self.stall_s:.0f} ms); is the controller too slow?",
            )

    def _read_loop(self) -> None:
        ser = self.ser
        # pyserial's socket:// handler reports in_waiting as 0 or 1 (readable or not), so reading
        # in_waiting bytes would take one byte a pass and fall behind the telemetry: read what
        # the socket holds in one call there (its read returns at the port's short timeout)
        burst = 4096 if _is_socket(ser) else 0
        while self._alive.is_set():
            try:
                n = ser.in_waiting
                data = ser.read(burst if (burst and n > 0) else (n if n > 0 else 1))
            except Exception as exc:  # device unplugged, socket closed, ...
                if self._alive.is_set():
                    self.log.event("link_error", error=str(exc))
                    if self._armed:
                        self.stop("LINK", f"serial link failed: {exc}")
                    with self._cv:
                        self._cv.notify_all()
                return
            t = self.log.now()
            if data:
                nbad = self.reader.n_bad
                for raw, msg in self.reader.feed(data):
                    self._on_frame(t, raw, msg)
                if self.reader.n_bad != nbad:
                    for raw, why in self.reader.last_bad[-(self.reader.n_bad - nbad) :]:
                        self.log.bad(t, raw, why)
            else:
                time.sleep(0.0005)  # URL handlers without a blocking read timeout
            self._check_monitors(self.log.now())

    # ------------------------------------------------------------------ stats
    def counters(self) -> dict[str, Any]:
        return {
            "tx_frames": self.n_tx,
            "tx_set": self.n_sets,
            "rx_frames": self.reader.n_frames,
            "rx_bad": self.reader.n_bad,
            "rx_bad_by_kind": dict(self.reader.bad_by_kind),
            "rx_resync_partial": self.reader.n_resync,
            "rx_state": self.n_states,
            "rx_state_wrong_size": self.n_bad_state_shape,
            "rx_state_duplicate": self.n_duplicate_states,
            "rx_shape": self.n_shapes,
            "naks": len(self.naks),
            "faults": len(self.faults),
            "unanswered_set": len(self._sent_at),
        }
