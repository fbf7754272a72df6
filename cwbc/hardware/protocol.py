"""Wire protocol v1 between the host and a continuum robot (see ``docs/reference/protocol.md``).

Every frame is one ASCII line ``BODY*CRC\\n``.  ``BODY`` is comma-separated fields, the first
the message type; ``CRC`` is the CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
no final xor) of the BODY bytes as four upper-case hex digits.  A frame whose CRC or shape is
wrong is dropped and counted (:class:`FrameReader`), never acted on.

Messages (N = number of actuators, values in metres):

========  =========================================  ===========================================
from      frame                                       meaning
========  =========================================  ===========================================
host      ``HELLO``                                   handshake
robot     ``HELLO,1,<N>,<firmware name>``             protocol version, actuator count, name
host      ``SET,<seq>,<v1>,...,<vN>``                 actuation setpoints -> ``ACK,<seq>`` or
                                                      ``NAK,<seq>,<reason>``
host      ``PING,<seq>``                              -> ``ACK,<seq>``
host      ``STOP``                                    latched emergency stop -> ``ACK,STOP``
host      ``RESET``                                   clears the stop / fault -> ``ACK,RESET``
robot     ``STATE,<seq>,<t_ms>,<v1>,...,<vN>``        measured actuation (unasked, periodic)
robot     ``SHAPE,<t_ms>,<x1>,<y1>,<z1>,...``         measured backbone points (optional)
robot     ``FAULT,<code>,<text>``                     e.g. ``WATCHDOG``: holds, refuses SET
========  =========================================  ===========================================

Numbers: ``seq`` and ``t_ms`` are unsigned decimal integers below 2**32; values are decimal
fixed-point numbers (:data:`VALUE_DECIMALS` digits after the point when the host writes them,
any ``strtod``-style decimal when it reads them).  Free text (firmware name, fault text) may
not contain ``,``, ``*`` or control characters.
"""

from __future__ import annotations

import binascii
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import ClassVar

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_BAUD",
    "MAX_FRAME_BYTES",
    "VALUE_DECIMALS",
    "NAK_REASONS",
    "crc16",
    "crc16_reference",
    "FrameError",
    "Hello",
    "HelloReply",
    "Set",
    "Ping",
    "Stop",
    "Reset",
    "Ack",
    "Nak",
    "State",
    "Shape",
    "Fault",
    "Message",
    "encode_body",
    "encode",
    "decode",
    "format_value",
    "FrameReader",
]

PROTOCOL_VERSION = 1
DEFAULT_BAUD = 115200
#: Longest accepted frame, newline excluded (bytes).  Longer lines are dropped and counted.
MAX_FRAME_BYTES = 2048
#: Digits after the decimal point of every value the host writes (1 micrometre resolution).
VALUE_DECIMALS = 6
#: Reasons a robot may give in ``NAK,<seq>,<reason>``.
NAK_REASONS = ("RANGE", "ESTOP", "FORMAT")
_SEQ_MAX = 2**32 - 1


class FrameError(ValueError):
    """A line that is not a valid protocol-v1 frame (bad CRC, shape, field or type)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        #: One of ``"crc"``, ``"shape"``, ``"type"``, ``"field"``, ``"length"``, ``"encoding"``.
        self.kind = kind
        self.detail = detail


# --------------------------------------------------------------------------- CRC
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, no final xor).

    ``crc16(b"123456789") == 0x29B1``.  (``binascii.crc_hqx`` is exactly this CRC with the
    initial value passed in.)
    """
    return binascii.crc_hqx(data, 0xFFFF)


def crc16_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE, the textbook definition (used to test :func:`crc16`)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


# --------------------------------------------------------------------------- messages
def _check_seq(seq: int, name: str = "seq") -> int:
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= _SEQ_MAX:
        raise ValueError(f"{name} must be an integer in [0, {_SEQ_MAX}], got {seq!r}")
    return seq


def _check_text(text: str, name: str) -> str:
    if not isinstance(text, str) or any(c in text for c in ",*") or not all(32 <= ord(c) < 127 for c in text):
        raise ValueError(f"{name} must be printable ASCII without ',' or '*', got {text!r}")
    return text


def _check_values(values: Sequence[float], name: str) -> tuple[float, ...]:
    vals = tuple(float(v) for v in values)
    for i, v in enumerate(vals):
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] must be finite, got {v!r}")
    return vals


@dataclass(frozen=True)
class _Keyword:
    """A message that is its keyword alone (the class attribute ``keyword``), no fields."""

    keyword: ClassVar[str]

    def fields(self) -> list[str]:
        return [self.keyword]


@dataclass(frozen=True)
class Hello(_Keyword):
    """Host -> robot handshake request."""

    keyword = "HELLO"


@dataclass(frozen=True)
class HelloReply:
    """Robot -> host: protocol version, number of actuators, firmware name."""

    version: int
    n_actuators: int
    firmware: str

    def fields(self) -> list[str]:
        _check_seq(self.version, "version")
        _check_seq(self.n_actuators, "n_actuators")
        return ["HELLO", str(self.version), str(self.n_actuators), _check_text(self.firmware, "firmware")]


@dataclass(frozen=True)
class Set:
    """Host -> robot: actuation setpoints ``values (N,)`` in metres."""

    seq: int
    values: tuple[float, ...]

    def fields(self) -> list[str]:
        _check_seq(self.seq)
        vals = _check_values(self.values, "SET values")
        if not vals:
            raise ValueError("SET needs at least one value")
        return ["SET", str(self.seq)] + [format_value(v) for v in vals]


@dataclass(frozen=True)
class Ping:
    seq: int

    def fields(self) -> list[str]:
        return ["PING", str(_check_seq(self.seq))]


@dataclass(frozen=True)
class Stop(_Keyword):
    """Host -> robot: latched emergency stop."""

    keyword = "STOP"


@dataclass(frozen=True)
class Reset(_Keyword):
    """Host -> robot: clear a latched stop or fault."""

    keyword = "RESET"


@dataclass(frozen=True)
class Ack:
    """Robot -> host.  ``seq`` is an int for SET/PING, or the string ``"STOP"`` / ``"RESET"``."""

    seq: int | str

    def fields(self) -> list[str]:
        if isinstance(self.seq, str):
            if self.seq not in ("STOP", "RESET"):
                raise ValueError(f"ACK of a string must be STOP or RESET, got {self.seq!r}")
            return ["ACK", self.seq]
        return ["ACK", str(_check_seq(self.seq))]


@dataclass(frozen=True)
class Nak:
    seq: int
    reason: str

    def fields(self) -> list[str]:
        if self.reason not in NAK_REASONS:
            raise ValueError(f"NAK reason must be one of {NAK_REASONS}, got {self.reason!r}")
        return ["NAK", str(_check_seq(self.seq)), self.reason]


@dataclass(frozen=True)
class State:
    """Robot -> host: measured actuation ``values (N,)`` (m) at robot time ``t_ms``."""

    seq: int
    t_ms: int
    values: tuple[float, ...]

    def fields(self) -> list[str]:
        vals = _check_values(self.values, "STATE values")
        if not vals:
            raise ValueError("STATE needs at least one value")
        return ["STATE", str(_check_seq(self.seq)), str(_check_seq(self.t_ms, "t_ms"))] + [
            format_value(v) for v in vals
        ]


@dataclass(frozen=True)
class Shape:
    """Robot -> host: measured backbone points, flattened ``(x1, y1, z1, x2, ...)`` (m)."""

    t_ms: int
    values: tuple[float, ...]

    def fields(self) -> list[str]:
        vals = _check_values(self.values, "SHAPE values")
        if not vals or len(vals) % 3:
            raise ValueError(f"SHAPE needs a positive multiple of 3 values, got {len(vals)}")
        return ["SHAPE", str(_check_seq(self.t_ms, "t_ms"))] + [format_value(v) for v in vals]

    @property
    def points(self) -> list[tuple[float, float, float]]:
        v = self.values
        return [(v[i], v[i + 1], v[i + 2]) for i in range(0, len(v), 3)]


@dataclass(frozen=True)
class Fault:
    """Robot -> host: a fault (``WATCHDOG`` or firmware-specific code) with a short text."""

    code: str
    text: str = ""

    def fields(self) -> list[str]:
        code = _check_text(self.code, "fault code")
        if not code:
            raise ValueError("fault code must not be empty")
        return ["FAULT", code, _check_text(self.text, "fault text")]


Message = Hello | HelloReply | Set | Ping | Stop | Reset | Ack | Nak | State | Shape | Fault


# --------------------------------------------------------------------------- encoding
def format_value(v: float) -> str:
    """A value as it goes on the wire: fixed point, :data:`VALUE_DECIMALS` decimals, no ``-0``."""
    s = f"{v:.{VALUE_DECIMALS}f}"
    if s.startswith("-") and float(s) == 0.0:
        s = s[1:]
    return s


def encode_body(body: str) -> bytes:
    """``BODY`` -> the frame ``BODY*CRC\\n`` (bytes)."""
    raw = body.encode("ascii")
    return raw + b"*" + f"{crc16(raw):04X}".encode("ascii") + b"\n"


def encode(msg: Message) -> bytes:
    """A message -> its frame, ``b"SET,1,0.000000,...*ABCD\\n"``."""
    return encode_body(",".join(msg.fields()))


def _int(text: str, name: str) -> int:
    if not text.isdigit() or len(text) > 10:
        raise FrameError("field", f"{name} must be an unsigned decimal integer, got {text!r}")
    v = int(text)
    if v > _SEQ_MAX:
        raise FrameError("field", f"{name} must be below 2**32, got {text!r}")
    return v


_FLOAT_CHARS = frozenset("0123456789+-.eE")


def _float(text: str, name: str) -> float:
    if not text or not set(text) <= _FLOAT_CHARS:
        raise FrameError("field", f"{name} must be a decimal number, got {text!r}")
    try:
        v = float(text)
    except ValueError:
        raise FrameError("field", f"{name} must be a decimal number, got {text!r}") from None
    if not math.isfinite(v):
        raise FrameError("field", f"{name} must be finite, got {text!r}")
    return v


def _text(text: str, name: str) -> str:
    if not all(32 <= ord(c) < 127 for c in text):
        raise FrameError("field", f"{name} must be printable ASCII")
    return text


def _floats(items: list[str], name: str) -> tuple[float, ...]:
    return tuple(_float(t, f"{name}[{i}]") for i, t in enumerate(items))


def _nfields(f: list[str], n: int, what: str) -> None:
    if len(f) != n:
        raise FrameError("shape", f"{what} has {len(f)} fields, expected {n}")


def _parse_body(f: list[str]) -> Message:
    kind = f[0]
    n = len(f)
    if kind == "HELLO":
        if n == 1:
            return Hello()
        _nfields(f, 4, "HELLO reply")
        return HelloReply(_int(f[1], "version"), _int(f[2], "n_actuators"), _text(f[3], "firmware"))
    if kind == "SET":
        if n < 3:
            raise FrameError("shape", f"SET has {n} fields, expected at least 3")
        return Set(_int(f[1], "seq"), _floats(f[2:], "SET value"))
    if kind == "PING":
        _nfields(f, 2, "PING")
        return Ping(_int(f[1], "seq"))
    if kind == "STOP":
        _nfields(f, 1, "STOP")
        return Stop()
    if kind == "RESET":
        _nfields(f, 1, "RESET")
        return Reset()
    if kind == "ACK":
        _nfields(f, 2, "ACK")
        return Ack(f[1] if f[1] in ("STOP", "RESET") else _int(f[1], "seq"))
    if kind == "NAK":
        _nfields(f, 3, "NAK")
        if f[2] not in NAK_REASONS:
            raise FrameError("field", f"NAK reason must be one of {NAK_REASONS}, got {f[2]!r}")
        return Nak(_int(f[1], "seq"), f[2])
    if kind == "STATE":
        if n < 4:
            raise FrameError("shape", f"STATE has {n} fields, expected at least 4")
        return State(_int(f[1], "seq"), _int(f[2], "t_ms"), _floats(f[3:], "STATE value"))
    if kind == "SHAPE":
        if n < 5 or (n - 2) % 3:
            raise FrameError("shape", f"SHAPE needs t_ms and a positive multiple of 3 values, got {n - 2} values")
        return Shape(_int(f[1], "t_ms"), _floats(f[2:], "SHAPE value"))
    if kind == "FAULT":
        _nfields(f, 3, "FAULT")
        if not f[1]:
            raise FrameError("field", "FAULT code is empty")
        return Fault(_text(f[1], "fault code"), _text(f[2], "fault text"))
    raise FrameError("type", f"unknown message type {kind[:16]!r}")


def decode(line: bytes | str) -> Message:
    """One frame (with or without its trailing ``\\n``/``\\r\\n``) -> a message.

    Raises :class:`FrameError` (with ``.kind``) for a bad CRC, a malformed frame or an unknown
    message; nothing else.
    """
    if isinstance(line, str):
        try:
            line = line.encode("ascii")
        except UnicodeEncodeError:
            raise FrameError("encoding", "frame is not ASCII") from None
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    return _decode_line(line)


def _decode_line(line: bytes) -> Message:
    """Decode one line with its newline and carriage return already removed."""
    if len(line) > MAX_FRAME_BYTES:
        raise FrameError("length", f"frame of {len(line)} bytes exceeds {MAX_FRAME_BYTES}")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star - 1 != 4:
        raise FrameError("shape", "frame does not end in *XXXX (4 hex digits of CRC)")
    body, crc_text = line[:star], line[star + 1 :]
    try:
        crc_given = int(crc_text.decode("ascii"), 16) if all(c in b"0123456789ABCDEF" for c in crc_text) else -1
    except UnicodeDecodeError:  # pragma: no cover - guarded by the check above
        crc_given = -1
    if crc_given < 0:
        raise FrameError("shape", f"CRC field {crc_text[:8]!r} is not 4 upper-case hex digits")
    if crc16(body) != crc_given:
        raise FrameError("crc", f"CRC {crc_given:04X} does not match body (computed {crc16(body):04X})")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError("encoding", "body is not ASCII") from None
    if not text:
        raise FrameError("shape", "empty body")
    return _parse_body(text.split(","))


# --------------------------------------------------------------------------- stream reader
class FrameReader:
    """Split a byte stream into frames and decode them; bad frames are dropped and counted.

    Feed arbitrary chunks with :meth:`feed`; it yields ``(raw_line, message)`` for every valid
    frame.  ``raw_line`` is the frame without its newline.  Counters: :attr:`n_frames` (valid),
    :attr:`n_bad` (dropped) and :attr:`bad_by_kind` (per :class:`FrameError` kind).  The most
    recent dropped lines are kept in :attr:`last_bad` (at most 16) for logs.
    """

    def __init__(self, max_frame: int = MAX_FRAME_BYTES, resync: bool = False) -> None:
        self.max_frame = int(max_frame)
        self._buf = bytearray()
        self._overlong = False
        #: With ``resync=True`` (a host joining a stream that is already running) an invalid
        #: *first* line is the tail of a frame sent before the port was opened: it is dropped
        #: and counted in :attr:`n_resync`, not in :attr:`n_bad`.
        self._first = bool(resync)
        self.n_resync = 0
        self.n_frames = 0
        self.n_bad = 0
        self.bad_by_kind: dict[str, int] = {}
        self.last_bad: list[tuple[bytes, str]] = []

    def _bad(self, raw: bytes, kind: str, detail: str) -> None:
        self.n_bad += 1
        self.bad_by_kind[kind] = self.bad_by_kind.get(kind, 0) + 1
        self.last_bad.append((bytes(raw[:64]), f"{kind}: {detail}"))
        del self.last_bad[:-16]

    def feed(self, data: bytes) -> Iterator[tuple[bytes, Message]]:
        buf = self._buf
        buf += data
        while True:
            nl = buf.find(b"\n")
            if nl < 0:
                if len(buf) > self.max_frame + 1:
                    # too long without a newline: drop what we have, and the rest of the line
                    if not self._overlong:
                        self._bad(bytes(buf), "length", f"line longer than {self.max_frame} bytes")
                    self._overlong = True
                    buf.clear()
                return
            raw = bytes(buf[:nl])
            del buf[: nl + 1]
            if self._overlong:
                self._overlong = False
                continue
            if raw.endswith(b"\r"):
                raw = raw[:-1]
            if not raw:
                continue  # blank lines are ignored, not counted
            first, self._first = self._first, False
            if len(raw) > self.max_frame:
                self._bad(raw, "length", f"line longer than {self.max_frame} bytes")
                continue
            try:
                msg = _decode_line(raw)
            except FrameError as exc:
                if first:
                    self.n_resync += 1
                    continue
                self._bad(raw, exc.kind, exc.detail)
                continue
            self.n_frames += 1
            yield raw, msg
