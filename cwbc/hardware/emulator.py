"""A robot emulator that speaks wire protocol v1 on a pseudo-terminal or a TCP socket.

It behaves like the reference firmware (``examples/firmware/``): answers ``HELLO``,
acknowledges or refuses ``SET`` (``RANGE`` outside the limits, ``ESTOP`` while stopped or
faulted, ``FORMAT`` for a wrong number of values), latches ``STOP`` until ``RESET``, streams
``STATE`` at its telemetry rate (and ``SHAPE`` if asked), and raises ``FAULT,WATCHDOG`` when no
valid frame arrived for the watchdog period (it then holds position and refuses ``SET`` until
``RESET``).  Behind the protocol runs a plant: the measured actuation follows the setpoint
through a first-order actuator lag (time constant ``lag_s``) with optional sensor noise; the
``SHAPE`` frames carry the nominal backbone (``plant="nominal"``) or the Cosserat rod's
(``plant="cosserat"``, :class:`cwbc.plant.CosseratPlant`).

Faults are injected on demand: ``drop`` (probability that a frame in either direction is lost),
``corrupt`` (probability that an outgoing frame has one byte changed or is truncated),
``delay_ms`` (every outgoing frame is held back), ``freeze_after_s`` (the robot goes silent:
no telemetry, no answers), ``fault_after_s`` / ``nak_after_s`` (a spontaneous ``FAULT`` or a
``NAK`` of the next ``SET``) -- these three timers start at the first valid frame the
emulator receives (the host's HELLO), so start-up time does not matter -- ``n_actuators`` (advertise a different actuator count), and
:meth:`RobotEmulator.inject_fault` / :meth:`RobotEmulator.freeze` at run time.
``wire_baud`` models the wire time of the emulator's own transmissions (10 bits per byte).

Usage::

    emu = RobotEmulator(RobotSpec.default(), EmulatorConfig(), link="pty")
    emu.start()            # background thread
    print(emu.port)        # /dev/pts/N -- open it with pyserial
    ...
    emu.stop()
"""

from __future__ import annotations

import collections
import errno
import math
import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .._checks import bounded, choice, validate_fields
from ..model import backbone
from ..plant import PLANT_KINDS, CosseratPlant
from ..robot import RobotSpec
from . import protocol as P

__all__ = ["EmulatorConfig", "RobotEmulator", "PLANTS"]

PLANTS = PLANT_KINDS  # the plants by name: cwbc.plant.PLANT_KINDS


@dataclass(frozen=True)
class EmulatorConfig:
    """Emulated robot and fault injection (SI units; probabilities in [0, 1]).

    telemetry_hz : STATE rate (Hz, > 0).   shape_hz : SHAPE rate (Hz, 0 = never).
    lag_s : actuator time constant (s, 0 = the actuator jumps to the setpoint).
    noise_m : standard deviation of the measurement noise on STATE (m).
    watchdog_s : fault when no valid frame arrived for this long (s).
    clock_start_ms : the robot clock's ``t_ms`` at start (ms, 0 <= value < 2**32); a value just
    below 2**32 makes the 32-bit clock wrap during a run.
    """

    plant: str = choice("nominal", PLANTS)
    telemetry_hz: float = bounded(200.0, gt=0, unit="Hz")
    shape_hz: float = bounded(0.0, ge=0, unit="Hz")
    points_per_segment: int = bounded(10, ge=1, integer=True)
    lag_s: float = bounded(0.02, ge=0, unit="s")
    noise_m: float = bounded(0.0, ge=0, unit="m")
    watchdog_s: float = bounded(0.25, gt=0, unit="s")
    drop: float = bounded(0.0, ge=0, le=1)
    corrupt: float = bounded(0.0, ge=0, le=1)
    delay_ms: float = bounded(0.0, ge=0, unit="ms")
    freeze_after_s: float | None = bounded(None, ge=0, optional=True, unit="s")
    fault_after_s: float | None = bounded(None, ge=0, optional=True, unit="s")
    nak_after_s: float | None = bounded(None, ge=0, optional=True, unit="s")
    n_actuators: int | None = bounded(None, ge=1, integer=True, optional=True)
    firmware: str = "cwbc-emulator"
    wire_baud: float | None = bounded(None, gt=0, optional=True, unit="bits per second")
    seed: int = 0
    clock_start_ms: int = bounded(0, ge=0, lt=2**32, integer=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        P._check_text(self.firmware, "firmware")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Transport:
    """Non-blocking byte pipe: a pty master, or a listening TCP socket with one client."""

    def __init__(self, link: str) -> None:
        self.kind = "pty" if link == "pty" else "socket"
        self._client: socket.socket | None = None
        self._server: socket.socket | None = None
        self._master = self._slave = -1
        if link == "pty":
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)  # no echo, no line discipline, before anyone opens it
            os.set_blocking(self._master, False)
            self.port = os.ttyname(self._slave)
        elif link.startswith("socket://"):
            hostport = link[len("socket://") :].rstrip("/")
            host, _, port = hostport.rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"link must be 'pty' or 'socket://HOST:PORT', got {link!r}")
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((host, int(port)))
            srv.listen(1)
            srv.setblocking(False)
            self._server = srv
            self.port = f"socket://{host}:{srv.getsockname()[1]}"
        else:
            raise ValueError(f"link must be 'pty' or 'socket://HOST:PORT', got {link!r}")

    def wait_fds(self) -> list[int | socket.socket]:
        if self.kind == "pty":
            return [self._master]
        return [self._client] if self._client is not None else [self._server]  # type: ignore[list-item]  # set for a socket link

    def read(self) -> bytes:
        if self.kind == "pty":
            try:
                return os.read(self._master, 65536)
            except BlockingIOError:
                return b""
            except OSError as exc:  # EIO: no slave side open
                if exc.errno == errno.EIO:
                    return b""
                raise
        if self._client is None:
            try:
                conn, _ = self._server.accept()  # type: ignore[union-attr]
            except BlockingIOError:
                return b""
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client = conn
            return b""
        try:
            data = self._client.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:  # client closed
            self._client.close()
            self._client = None
        return data

    def write(self, data: bytes) -> int:
        """Write as much as fits; returns the number of bytes written (0 when nobody listens)."""
        try:
            if self.kind == "pty":
                return os.write(self._master, data)
            if self._client is None:
                return len(data)  # nobody connected: the bytes go nowhere
            return self._client.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            return 0

    @property
    def connected(self) -> bool:
        return self.kind == "pty" or self._client is not None

    def close(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        for s in (self._client, self._server):
            if s is not None:
                s.close()
        self._client = self._server = None


class RobotEmulator:
    """Protocol-v1 robot on a pty (``link="pty"``) or TCP (``link="socket://127.0.0.1:0"``).

    Attributes after :meth:`start`: :attr:`port` (what a host opens with pyserial),
    :attr:`counters` (frames in/out, bad, dropped, corrupted, NAKs, ...), :attr:`received_sets`
    (the values of every SET the robot accepted *or* refused, newest last), :attr:`q`
    (actuator positions, (nq,)), :attr:`estop`, :attr:`fault`.
    """

    def __init__(self, spec: RobotSpec, config: EmulatorConfig | None = None, link: str = "pty") -> None:
        self.spec = spec
        self.config = config or EmulatorConfig()
        cfg = self.config
        self._shape_fn = None
        if cfg.plant == "cosserat" or cfg.shape_hz > 0:
            self._shape_fn = self._make_shape_fn(cfg.plant)
        self._rng = np.random.default_rng(cfg.seed)
        self._transport = _Transport(link)
        self.port = self._transport.port
        self._reader = P.FrameReader()
        self._lock = threading.Lock()
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self.q = np.zeros(spec.nq)
        self.setpoint = np.zeros(spec.nq)
        self.estop = False
        self.fault: str | None = None
        self.frozen = False
        self._inject: list[tuple[str, str]] = []
        self._nak_pending = False
        self._nak_done = False
        self._fault_done = False
        self._armed = False
        self._last_rx = 0.0
        self._out: collections.deque[tuple[float, bytes]] = collections.deque()
        self._pending = bytearray()
        self._wire_free = 0.0
        self.received_sets: collections.deque[tuple[float, ...]] = collections.deque(maxlen=200000)
        self.counters: collections.Counter[str] = collections.Counter()
        self._t0 = time.monotonic()
        self._t_first: float | None = None
        self._state_seq = 0

    # ------------------------------------------------------------------ plant
    def _make_shape_fn(self, plant: str) -> Callable[[np.ndarray], np.ndarray]:
        if plant == "nominal":
            pps = self.config.points_per_segment
            return lambda q: backbone(self.spec, q, points_per_segment=pps)
        rod = CosseratPlant(self.spec, points_per_segment=self.config.points_per_segment)
        rod.equilibrium(self.spec.zero())  # build (and compile) the solver now, not mid-run
        return lambda q: rod.equilibrium(q)

    def _advance(self, dt: float) -> None:
        tau = self.config.lag_s
        if tau <= 0:
            self.q = self.setpoint.copy()
        else:
            self.q = self.q + (self.setpoint - self.q) * (1.0 - math.exp(-dt / tau))

    # ------------------------------------------------------------------ control
    def start(self) -> RobotEmulator:
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="cwbc-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._transport.close()

    def __enter__(self) -> RobotEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve(self, duration: float | None = None, on_port: Callable[[str], None] | None = None) -> dict[str, int]:
        """Run in the foreground until ``duration`` seconds passed (None: until Ctrl-C or
        SIGTERM raised as KeyboardInterrupt); ``on_port(port)`` is called once it listens.
        Returns the counters."""
        self.start()
        if on_port is not None:
            on_port(self.port)
        try:
            end = None if duration is None else time.monotonic() + duration
            while end is None or time.monotonic() < end:
                time.sleep(0.05 if end is None else max(0.0, min(0.05, end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
        return dict(self.counters)

    def inject_fault(self, code: str = "INJECTED", text: str = "fault injected by the emulator") -> None:
        """Raise a fault now: ``FAULT,<code>,<text>`` is sent, the robot holds and refuses SET."""
        P._check_text(code, "fault code")
        P._check_text(text, "fault text")
        with self._lock:
            self._inject.append((code, text))

    def freeze(self) -> None:
        """The robot goes silent (no telemetry, no answers) from now on."""
        self.frozen = True

    def elapsed(self) -> float:
        return time.monotonic() - self._t0

    def wait_connected(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self._transport.connected:
                return True
            time.sleep(0.005)
        return False

    # ------------------------------------------------------------------ wire
    def _send(self, msg: P.Message, now: float) -> None:
        if self.frozen:
            return
        frame = P.encode(msg)
        cfg = self.config
        self.counters["tx_frames"] += 1
        if cfg.drop and self._rng.random() < cfg.drop:
            self.counters["tx_dropped"] += 1
            return
        if cfg.corrupt and self._rng.random() < cfg.corrupt:
            self.counters["tx_corrupted"] += 1
            frame = self._corrupt(frame)
        release = now + cfg.delay_ms * 1e-3
        if cfg.wire_baud:
            release = max(release, self._wire_free)
            self._wire_free = release + len(frame) * 10.0 / float(cfg.wire_baud)
        self._out.append((release, frame))

    def _corrupt(self, frame: bytes) -> bytes:
        body = bytearray(frame[:-1])
        if self._rng.random() < 0.5 and len(body) > 2:  # truncate, keep the newline
            cut = int(self._rng.integers(1, len(body)))
            return bytes(body[:cut]) + b"\n"
        i = int(self._rng.integers(0, len(body)))
        old = body[i]
        new = old
        while new == old or new in (0x0A, 0x0D):
            new = int(self._rng.integers(0x20, 0x7F))
        body[i] = new
        return bytes(body) + b"\n"

    def _flush_out(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            self._pending += self._out.popleft()[1]
        if self._pending:
            n = self._transport.write(bytes(self._pending))
            del self._pending[:n]
            if len(self._pending) > 65536:  # nobody reads: throw the backlog away
                self.counters["tx_overflow_bytes"] += len(self._pending)
                self._pending.clear()

    # ------------------------------------------------------------------ protocol
    def _handle(self, msg: P.Message, now: float) -> None:
        nq = self.spec.nq
        if self.config.drop and self._rng.random() < self.config.drop:
            self.counters["rx_dropped"] += 1
            return
        self._armed = True
        self._last_rx = now
        if self._t_first is None:
            self._t_first = now
        if self.frozen:
            return
        if isinstance(msg, P.Hello):
            n = self.config.n_actuators if self.config.n_actuators is not None else nq
            self._send(P.HelloReply(P.PROTOCOL_VERSION, n, self.config.firmware), now)
        elif isinstance(msg, P.Set):
            self.counters["rx_set"] += 1
            self.received_sets.append(tuple(msg.values))
            if len(msg.values) != nq:
                reason = "FORMAT"
            elif self.estop or self.fault is not None:
                reason = "ESTOP"
            elif self._nak_pending:
                self._nak_pending = False
                self._nak_done = True
                reason = "RANGE"
            else:
                v = np.asarray(msg.values)
                reason = "RANGE" if (np.any(v < self.spec.q_min) or np.any(v > self.spec.q_max)) else ""
            if reason:
                self.counters[f"nak_{reason.lower()}"] += 1
                self._send(P.Nak(msg.seq, reason), now)
            else:
                self.setpoint = np.asarray(msg.values, dtype=float)
                self._send(P.Ack(msg.seq), now)
        elif isinstance(msg, P.Ping):
            self._send(P.Ack(msg.seq), now)
        elif isinstance(msg, P.Stop):
            self.counters["rx_stop"] += 1
            self.estop = True
            self.setpoint = self.q.copy()
            self._send(P.Ack("STOP"), now)
        elif isinstance(msg, P.Reset):
            self.counters["rx_reset"] += 1
            self.estop = False
            self.fault = None
            self.setpoint = self.q.copy()
            self._send(P.Ack("RESET"), now)
        else:  # a robot-to-host message sent to the robot
            self.counters["rx_unexpected"] += 1

    def _raise_fault(self, code: str, text: str, now: float) -> None:
        self.fault = code
        self.setpoint = self.q.copy()
        self.counters[f"fault_{code.lower()}"] += 1
        self._send(P.Fault(code, text), now)

    def _t_ms(self, now: float) -> int:
        return (self.config.clock_start_ms + int((now - self._t0) * 1000.0)) % (2**32)

    def _run(self) -> None:
        cfg = self.config
        period = 1.0 / cfg.telemetry_hz
        shape_period = 1.0 / cfg.shape_hz if cfg.shape_hz > 0 else math.inf
        last = time.monotonic()
        next_state = last
        next_shape = last + (shape_period if math.isfinite(shape_period) else 0.0)
        while not self._stop_evt.is_set():
            now = time.monotonic()
            t_wait = min(next_state, next_shape, now + 0.005) - now
            if self._out:
                t_wait = min(t_wait, self._out[0][0] - now)
            if self._pending:
                t_wait = min(t_wait, 0.001)
            try:
                readable, _, _ = select.select(self._transport.wait_fds(), [], [], max(0.0, t_wait))
            except (OSError, ValueError):
                break
            now = time.monotonic()
            if readable:
                data = self._transport.read()
                if data:
                    for _raw, msg in self._reader.feed(data):
                        self._handle(msg, now)
                    self.counters["rx_bad"] = self._reader.n_bad
            self._advance(now - last)
            last = now
            # fault timers count from the first valid frame (the host's HELLO), not from start-up
            el = (now - self._t_first) if self._t_first is not None else -1.0
            if cfg.freeze_after_s is not None and el >= cfg.freeze_after_s:
                self.frozen = True
            with self._lock:
                injected, self._inject = self._inject, []
            for code, text in injected:
                self._raise_fault(code, text, now)
            if cfg.fault_after_s is not None and not self._fault_done and el >= cfg.fault_after_s:
                self._fault_done = True
                self._raise_fault("INJECTED", f"fault injected at {cfg.fault_after_s:g} s", now)
            if cfg.nak_after_s is not None and not self._nak_done and el >= cfg.nak_after_s:
                self._nak_pending = True
            if self._armed and self.fault is None and not self.frozen and now - self._last_rx > cfg.watchdog_s:
                ms = int(round(cfg.watchdog_s * 1000))
                self._raise_fault("WATCHDOG", f"no valid frame for {ms} ms", now)
            if now >= next_state:
                meas = self.q
                if cfg.noise_m > 0:
                    meas = meas + self._rng.normal(0.0, cfg.noise_m, size=meas.shape)
                self._send(P.State(self._state_seq, self._t_ms(now), tuple(meas)), now)
                self._state_seq = (self._state_seq + 1) % (2**32)
                next_state += period
                if next_state < now:  # fell behind: do not burst
                    next_state = now + period
            if now >= next_shape and self._shape_fn is not None:
                try:
                    pts = np.asarray(self._shape_fn(np.clip(self.q, self.spec.q_min, self.spec.q_max))).reshape(-1)
                except (RuntimeError, ValueError) as exc:  # e.g. the rod did not converge
                    if self.fault is None:
                        self._raise_fault("PLANT", str(exc)[:60].replace(",", ";").replace("*", "x"), now)
                else:
                    self._send(P.Shape(self._t_ms(now), tuple(pts)), now)
                next_shape += shape_period
                if next_shape < now:
                    next_shape = now + shape_period
            self._flush_out(now)
