"""The reference firmware's protocol core (examples/firmware/, C++) compiled on the host with g++
and checked against the Python implementation: same CRC, same accept/reject decisions, the
robot-side behaviour (ACK / NAK / STOP / RESET / watchdog).  Skipped when g++ is missing."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cwbc.hardware import protocol as P

FW = Path(__file__).resolve().parents[2] / "examples" / "firmware" / "cwbc_robot"
GXX = shutil.which("g++")
pytestmark = pytest.mark.skipif(GXX is None, reason="g++ not found: the firmware host test needs a C++ compiler")


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    exe = tmp_path_factory.mktemp("fw") / "host_test"
    cmd = [
        GXX,
        "-std=c++11",
        "-O1",
        "-Wall",
        "-Wextra",
        "-Werror",
        f"-DCWBC_MAX_FRAME={P.MAX_FRAME_BYTES}",
        "-o",
        str(exe),
        str(FW / "host_test.cpp"),
        str(FW / "cwbc_protocol.cpp"),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return exe


def talk(exe, lines):
    """Feed lines (bytes); returns, per input line, (frames sent in reply, bad, frames, unexpected)."""
    data = b"".join(line + b"\n" for line in lines)
    out = subprocess.run([str(exe)], input=data, capture_output=True, timeout=30).stdout
    result, pending = [], []
    for raw in out.split(b"\n")[:-1]:
        if raw.startswith(b"#"):
            bad, frames, unexpected = (int(x) for x in raw[1:].split())
            result.append((pending, bad, frames, unexpected))
            pending = []
        else:
            pending.append(P.decode(raw))  # every firmware frame must decode in Python
    assert len(result) == len(lines)
    return result


def enc(msg):
    return P.encode(msg).rstrip(b"\n")


Q_OK = tuple([0.001, -0.002, 0.003] * 3)


def test_robot_behaviour(harness):
    too_far = (0.0301,) + Q_OK[1:]
    script = [
        enc(P.Hello()),
        enc(P.Set(1, Q_OK)),
        b"!state",
        enc(P.Set(2, too_far)),
        enc(P.Set(3, Q_OK[:3])),
        enc(P.Ping(4)),
        enc(P.Set(5, Q_OK))[:-1] + b"0",  # bad CRC (or '0' -> different digit)
        enc(P.Set(6, Q_OK))[:20],  # truncated
        b"SET,7," + b"0.0," * 700 + b"0.0*0000",  # overlong
        enc(P.Stop()),
        enc(P.Set(8, Q_OK)),
        enc(P.Reset()),
        enc(P.Set(9, Q_OK)),
        enc(P.State(1, 2, (0.0,))),  # a robot-to-host frame: valid, ignored
        b"@100",
        b"@351",  # 251 ms after the last valid frame (clock 100 since '@100'... see below)
        enc(P.Set(10, Q_OK)),
        enc(P.Reset()),
    ]
    r = talk(harness, script)
    replies = [x[0] for x in r]
    assert replies[0] == [P.HelloReply(1, 9, "cwbc-host-test")]
    assert replies[1] == [P.Ack(1)]
    assert replies[2][0].values == Q_OK  # STATE reports the accepted setpoint
    assert replies[3] == [P.Nak(2, "RANGE")]
    assert replies[4] == [P.Nak(3, "FORMAT")]
    assert replies[5] == [P.Ack(4)]
    assert replies[6] == [] and replies[7] == [] and replies[8] == []
    assert [x[1] for x in r[5:9]] == [0, 1, 2, 3]  # bad counter: CRC, truncated, overlong
    assert replies[9] == [P.Ack("STOP")]
    assert replies[10] == [P.Nak(8, "ESTOP")]
    assert replies[11] == [P.Ack("RESET")]
    assert replies[12] == [P.Ack(9)]
    assert replies[13] == [] and r[13][3] == 1
    # the last valid frame arrived at clock 0; at 100 ms nothing, at 351 ms the watchdog fires
    assert replies[14] == []
    assert len(replies[15]) == 1 and replies[15][0].code == "WATCHDOG"
    assert replies[16] == [P.Nak(10, "ESTOP")]
    assert replies[17] == [P.Ack("RESET")]


def test_value_formatting_matches_python(harness):
    """STATE values: same text as Python's format_value, except exactly at half-micrometre ties,
    where the firmware's integer rounding may differ by one micrometre (documented)."""
    exact = (0.0, -0.0, 1e-7, -4e-7, 0.0149995001, -0.0149996, 0.015, 0.0123456789, -0.0070000004)
    ties = (-5e-7, 5e-7, 2.5e-6, -0.0149985, 0.0000015, 0.0, 0.0, 0.0, 0.0)
    for vals, tol in ((exact, 0.0), (ties, 1.0000001e-6)):
        body = "SET,1," + ",".join(repr(v) for v in vals)
        r = talk(harness, [P.encode_body(body).rstrip(b"\n"), b"!state"])
        assert r[0][0] == [P.Ack(1)]
        fw = [float(x) for x in P.encode(r[1][0][0]).decode().split("*")[0].split(",")[3:]]
        py = [float(P.format_value(v)) for v in vals]
        assert all(abs(a - b) <= tol for a, b in zip(fw, py)), (fw, py)


host_bodies = st.one_of(
    st.builds(
        lambda s, v: P.Set(s, tuple(v)),
        st.integers(0, 2**32 - 1),
        st.lists(st.floats(-0.02, 0.02), min_size=1, max_size=12),
    ),
    st.builds(P.Ping, st.integers(0, 2**32 - 1)),
    st.sampled_from([P.Hello(), P.Stop(), P.Reset(), P.Ack("STOP"), P.Nak(3, "RANGE"), P.Fault("X", "y")]),
    st.builds(
        P.State, st.integers(0, 99), st.integers(0, 99), st.lists(st.floats(-1, 1), min_size=1, max_size=3).map(tuple)
    ),
).map(enc)


def mutate(data, frame):
    kind = data.draw(st.sampled_from(["none", "flip", "truncate", "insert", "junk", "field"]))
    b = bytearray(frame)
    if kind == "flip":
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255).filter(lambda x: x not in (10,)))
    elif kind == "truncate":
        b = b[: data.draw(st.integers(0, len(b) - 1))]
    elif kind == "insert":
        i = data.draw(st.integers(0, len(b)))
        b[i:i] = data.draw(st.binary(min_size=1, max_size=3)).replace(b"\n", b"")
    elif kind == "junk":
        b = bytearray(data.draw(st.binary(max_size=60)).replace(b"\n", b""))
    elif kind == "field":  # a valid CRC over a body with a doctored field
        body = bytes(b).rsplit(b"*", 1)[0]
        parts = body.split(b",")
        i = data.draw(st.integers(0, len(parts) - 1))
        parts[i] = data.draw(
            st.sampled_from(
                [
                    b"",
                    b"1e",
                    b"nan",
                    b"-",
                    b"+.5",
                    b"5.",
                    b"1e-3",
                    b"0x1",
                    b"4294967296",
                    b"01",
                    b" 1",
                    b"1.5e5.3",
                    b"\x7f",
                    b"\xc3\xa9",
                    b"RANGE",
                    b"STOP",
                ]
            )
        )
        nb = b",".join(parts)
        b = (
            bytearray(P.encode_body(nb.decode("latin-1")).rstrip(b"\n"))
            if all(c < 128 for c in nb)
            else bytearray(nb + b"*" + f"{P.crc16(nb):04X}".encode())
        )
    if b.startswith(b"@") or b == b"!state":  # harness commands, not wire data
        b[0:0] = b"X"
    return bytes(b)


def python_verdict(line):
    """'blank', 'bad', 'host' (a host-to-robot message) or 'other' (valid, robot-to-host)."""
    raw = line[:-1] if line.endswith(b"\r") else line
    if not raw:
        return "blank"
    if len(raw) > P.MAX_FRAME_BYTES:
        return "bad"
    try:
        m = P.decode(raw)
    except P.FrameError:
        return "bad"
    return "host" if isinstance(m, (P.Hello, P.Set, P.Ping, P.Stop, P.Reset)) else "other"


@given(st.data())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_property_firmware_and_python_agree_on_every_line(harness, data):
    """Random valid, corrupted, truncated and doctored frames: the C++ parser drops exactly the
    lines the Python decoder rejects, and answers only valid host frames."""
    lines = [mutate(data, data.draw(host_bodies)) for _ in range(40)]
    r = talk(harness, lines)
    prev_bad = prev_frames = prev_unexp = 0
    for line, (replies, bad, frames, unexp) in zip(lines, r):
        verdict = python_verdict(line)
        d_bad, d_frames, d_unexp = bad - prev_bad, frames - prev_frames, unexp - prev_unexp
        if verdict == "blank":
            assert (d_bad, d_frames, replies) == (0, 0, []), line
        elif verdict == "bad":
            assert (d_bad, d_frames, replies) == (1, 0, []), line
        elif verdict == "other":
            assert (d_bad, d_frames, d_unexp, replies) == (0, 1, 1, []), line
        else:
            assert (d_bad, d_frames, d_unexp) == (0, 1, 0), line
            assert len(replies) == 1, line
        prev_bad, prev_frames, prev_unexp = bad, frames, unexp
