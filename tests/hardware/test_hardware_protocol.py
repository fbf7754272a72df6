"""Wire protocol v1: CRC, encoder/decoder, stream reader (including property-based tests)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cwbc.hardware import protocol as P


# ---------------------------------------------------------------------------- CRC
def test_crc_check_value():
    # the catalogue check value of CRC-16/CCITT-FALSE
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16_reference(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_crc_fast_equals_bitwise_definition(data):
    assert P.crc16(data) == P.crc16_reference(data)


def test_frame_layout():
    raw = P.encode(P.Ping(7))
    assert raw == b"PING,7*" + f"{P.crc16(b'PING,7'):04X}".encode() + b"\n"
    assert P.encode(P.Set(3, (0.0, -0.0123456, 0.015))).startswith(b"SET,3,0.000000,-0.012346,0.015000*")
    # no negative zero on the wire
    assert b"-0.000000" not in P.encode(P.Set(1, (-1e-9,)))


ALL = [
    P.Hello(),
    P.HelloReply(1, 9, "cwbc-fw 1.0"),
    P.Set(0, (0.001, -0.002, 0.003)),
    P.Ping(2**32 - 1),
    P.Stop(),
    P.Reset(),
    P.Ack(5),
    P.Ack("STOP"),
    P.Ack("RESET"),
    P.Nak(5, "RANGE"),
    P.Nak(6, "ESTOP"),
    P.Nak(7, "FORMAT"),
    P.State(11, 123456, (0.0, 0.01, -0.01)),
    P.Shape(99, (0.0, 0.0, 0.05, 0.001, 0.0, 0.1)),
    P.Fault("WATCHDOG", "no valid frame for 250 ms"),
]


@pytest.mark.parametrize("msg", ALL, ids=lambda m: type(m).__name__)
def test_roundtrip_every_message(msg):
    assert P.decode(P.encode(msg)) == msg
    assert P.decode(P.encode(msg).rstrip(b"\n") + b"\r\n") == msg


@pytest.mark.parametrize(
    "body, kind",
    [
        ("XYZ,1", "type"),
        ("SET,1", "shape"),
        ("SET,-1,0.0", "field"),
        ("SET,1,abc", "field"),
        ("SET,1,nan", "field"),
        ("SET,1,1e999", "field"),
        ("SET,1,0.1,,0.2", "field"),
        ("PING", "shape"),
        ("PING,1,2", "shape"),
        ("PING,99999999999", "field"),
        ("NAK,1,WHY", "field"),
        ("STATE,1,2", "shape"),
        ("SHAPE,1,0.0,0.0", "shape"),
        ("FAULT,,text", "field"),
        ("", "shape"),
    ],
)
def test_decode_rejects_malformed_bodies_with_valid_crc(body, kind):
    with pytest.raises(P.FrameError) as ei:
        P.decode(P.encode_body(body))
    assert ei.value.kind == kind


def test_decode_rejects_bad_crc_and_framing():
    good = P.encode(P.Ping(1)).rstrip(b"\n")
    with pytest.raises(P.FrameError) as ei:
        P.decode(good[:-1] + (b"0" if good[-1:] != b"0" else b"1"))
    assert ei.value.kind == "crc"
    for bad in (b"PING,1", good[:-1], good.lower(), good + b"0", b"PING,1*XYZW", "SET,1,0.1*ÄÄÄÄ"):
        with pytest.raises(P.FrameError):
            P.decode(bad)
    with pytest.raises(P.FrameError) as ei:
        P.decode(P.encode_body("SET,1," + ",".join(["0.000000"] * 400)))
    assert ei.value.kind == "length"


def test_encoder_refuses_what_the_decoder_would_reject():
    with pytest.raises(ValueError):
        P.encode(P.Set(1, (math.nan,)))
    with pytest.raises(ValueError):
        P.encode(P.Set(-1, (0.0,)))
    with pytest.raises(ValueError):
        P.encode(P.Fault("A,B", "x"))
    with pytest.raises(ValueError):
        P.encode(P.Nak(1, "OOPS"))
    with pytest.raises(ValueError):
        P.encode(P.Shape(1, (0.0, 1.0)))


# ---------------------------------------------------------------------------- properties
finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)
seqs = st.integers(min_value=0, max_value=2**32 - 1)
text = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126, blacklist_characters=",*"), max_size=24)
messages = st.one_of(
    st.builds(P.Set, seqs, st.lists(finite, min_size=1, max_size=15).map(tuple)),
    st.builds(P.State, seqs, seqs, st.lists(finite, min_size=1, max_size=15).map(tuple)),
    st.builds(P.Shape, seqs, st.lists(finite, min_size=1, max_size=10).map(lambda v: tuple(v * 3))),
    st.builds(P.Ping, seqs),
    st.builds(P.Ack, seqs),
    st.builds(P.Nak, seqs, st.sampled_from(P.NAK_REASONS)),
    st.builds(P.HelloReply, st.integers(0, 9), st.integers(1, 64), text),
    st.builds(P.Fault, text.filter(bool), text),
    st.sampled_from([P.Hello(), P.Stop(), P.Reset(), P.Ack("STOP"), P.Ack("RESET")]),
)


def _quantized(msg):
    """What the receiver must see: values rounded to the wire's 6 decimals."""
    if hasattr(msg, "values"):
        vals = tuple(float(P.format_value(v)) for v in msg.values)
        return type(msg)(**{**msg.__dict__, "values": vals})
    return msg


@given(messages)
@settings(max_examples=400, deadline=None)
def test_property_roundtrip(msg):
    raw = P.encode(msg)
    assert raw.endswith(b"\n") and raw.count(b"\n") == 1 and len(raw) - 1 <= P.MAX_FRAME_BYTES
    got = P.decode(raw)
    assert got == _quantized(msg)
    if hasattr(msg, "values"):
        assert np.max(np.abs(np.subtract(got.values, msg.values))) <= 0.5e-6 + 1e-15


@given(messages, st.data())
@settings(max_examples=400, deadline=None)
def test_property_any_single_byte_change_is_rejected(msg, data):
    raw = bytearray(P.encode(msg)[:-1])
    i = data.draw(st.integers(0, len(raw) - 1))
    new = data.draw(st.integers(0, 255).filter(lambda b: b != raw[i] and b not in (10, 13)))
    raw[i] = new
    with pytest.raises(P.FrameError):
        P.decode(bytes(raw))


@given(messages, st.data())
@settings(max_examples=300, deadline=None)
def test_property_any_truncation_is_rejected(msg, data):
    raw = P.encode(msg)[:-1]
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(P.FrameError):
        P.decode(raw[:cut])


@given(st.binary(max_size=400))
@settings(max_examples=400, deadline=None)
def test_property_garbage_only_raises_frame_error(data):
    try:
        P.decode(data)
    except P.FrameError:
        pass


@given(
    st.lists(
        st.one_of(messages.map(lambda m: ("ok", m)), st.binary(max_size=40).map(lambda b: ("junk", b))), max_size=30
    ),
    st.integers(1, 50),
)
@settings(max_examples=200, deadline=None)
def test_property_reader_recovers_every_valid_frame_between_junk(items, chunk):
    """Valid frames survive any chunking and any junk lines between them; junk is counted."""
    stream = bytearray()
    expected = []
    n_junk = 0
    for kind, item in items:
        if kind == "ok":
            stream += P.encode(item)
            expected.append(_quantized(item))
        else:
            junk = item.replace(b"\n", b"").replace(b"\r", b"")
            if junk:
                try:
                    P.decode(junk)
                    continue  # astronomically unlikely: a valid frame by chance
                except P.FrameError:
                    pass
                stream += junk + b"\n"
                n_junk += 1
    reader = P.FrameReader()
    got = []
    for i in range(0, len(stream), chunk):
        got += [m for _, m in reader.feed(bytes(stream[i : i + chunk]))]
    assert got == expected
    assert reader.n_bad == n_junk
    assert reader.n_frames == len(expected)


def test_reader_drops_overlong_lines_and_resyncs():
    reader = P.FrameReader(max_frame=64)
    out = list(reader.feed(b"A" * 200))
    out += list(reader.feed(b"B" * 100 + b"\n" + P.encode(P.Ping(3))))
    assert [m for _, m in out] == [P.Ping(3)]
    assert reader.bad_by_kind == {"length": 1}


def test_reader_resync_ignores_only_a_partial_first_line():
    frame = P.encode(P.Ping(1))
    r = P.FrameReader(resync=True)
    got = [m for _, m in r.feed(frame[5:] + frame + b"junk\n")]
    assert got == [P.Ping(1)] and r.n_resync == 1 and r.n_bad == 1
    r = P.FrameReader(resync=True)  # a complete first frame is kept
    assert [m for _, m in r.feed(frame)] == [P.Ping(1)] and r.n_resync == 0
