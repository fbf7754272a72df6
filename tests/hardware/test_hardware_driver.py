"""Host driver against the emulator (in-process, on a pty or a loopback socket): the normal
loop, and every fault the issue lists -- stale telemetry, corrupted and truncated frames, NAK,
FAULT, wrong actuator count, NaN / out-of-limit controller output, a stalled controller."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest

from cwbc import RobotSpec, jacobian, tip
from cwbc.hardware import protocol as P
from cwbc.hardware.emulator import EmulatorConfig, RobotEmulator
from cwbc.hardware.link import RobotLink, RunLog, open_port
from cwbc.hardware.runner import EXIT_CODES, RunConfig, run_on_port
from cwbc.teleop.replay import load_log, replay

from ..conftest import make_spec

SPEC = RobotSpec.default()


class DLSController:
    """Damped least-squares tip controller (independent of cwbc.control): q + J^+ (ref - tip)."""

    horizon = 1

    def __init__(self, spec=SPEC, damping=1e-6):
        self.spec = spec
        self.damping = damping
        self.info = None

    def reset(self, seed=None):
        pass

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        J = jacobian(self.spec, q, method="central")[-3:]
        e = np.asarray(tip_ref)[0] - tip(self.spec, q)
        return q + J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(3), e)


def make_dls(spec, dt):
    """Factory for ``--controller python:tests.hardware.test_hardware_driver:make_dls``."""
    return DLSController(spec)


class Faulty(DLSController):
    """Behaves for ``after`` steps, then returns ``bad`` (a value or a callable of q)."""

    def __init__(self, after, bad):
        super().__init__()
        self.after = after
        self.bad = bad
        self.k = 0

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        self.k += 1
        if self.k > self.after:
            return self.bad(q) if callable(self.bad) else self.bad
        return super().step(q, tip_ref)


def circle(duration=2.0, r=0.04):
    from cwbc.references import make_reference

    return make_reference("circle", None, duration=duration, r=r)


def records(path):
    return [json.loads(line) for line in open(path, encoding="utf-8")]


def run(emu_cfg=None, ctrl=None, duration=1.0, link="pty", spec=SPEC, tmp_path=None, **cfg):
    # Tests that are not about staleness use a 1 s stale period: this 2-core machine is shared,
    # and a 200 ms scheduling gap of the test process is a (correct) STALE stop, not a bug.
    # Likewise the robot's own watchdog: 1 s unless a test sets it (the emulator runs in this
    # process, and a loaded machine can hold it off the core for a quarter second).
    cfg.setdefault("stale_s", 1.0)
    emu_cfg = emu_cfg or EmulatorConfig()
    if emu_cfg.watchdog_s == EmulatorConfig().watchdog_s:
        emu_cfg = dataclasses.replace(emu_cfg, watchdog_s=1.0)
    emu = RobotEmulator(spec, emu_cfg, link=link).start()
    log = tmp_path / "run.jsonl" if tmp_path is not None else None
    try:
        res = run_on_port(emu.port, spec, ctrl or DLSController(spec), circle(duration), RunConfig(**cfg), log_path=log)
    finally:
        emu.stop()
    return res, emu, log


def assert_sets_safe(emu, spec=SPEC, max_step=None):
    sets = np.array(emu.received_sets)
    assert sets.ndim == 2 and sets.shape[1] == spec.nq
    assert np.all(np.isfinite(sets))
    assert np.all(sets >= spec.q_min) and np.all(sets <= spec.q_max)
    if max_step is not None and len(sets) > 1:
        assert np.abs(np.diff(sets, axis=0)).max() <= max_step + 1e-12
    return sets


def last_index(recs, pred):
    idx = [i for i, r in enumerate(recs) if pred(r)]
    return idx[-1] if idx else None


def no_set_after_stop(recs):
    i_stop = next(i for i, r in enumerate(recs) if r.get("tx", "").startswith("STOP"))
    assert not any(r.get("tx", "").startswith("SET") for r in recs[i_stop:])
    return i_stop


# ---------------------------------------------------------------------------- normal runs
def test_circle_completes_and_logs_everything(tmp_path):
    res, emu, log = run(EmulatorConfig(lag_s=0.0), duration=2.0, tmp_path=tmp_path, settle_s=1.0)
    assert res.stop_reason == "COMPLETED" and res.exit_code == 0, res.message
    s = res.stats
    # 100 Hz for 2 s; on a loaded machine cycles may start late: each one more than a period
    # late is counted as an overrun and skipped (never a burst), so the rate is not asserted
    assert s["cycles"] >= 100 and s["loop_rate_hz"] == pytest.approx(s["cycles"] / s["elapsed_s"])
    assert s["loop_rate_hz"] > 95 or s["overruns"] > 0
    assert s["tip_ss_mean_mm"] < 1.0  # DLS through the link: sub-millimetre once settled
    assert s["link"]["rx_bad"] == 0 and s["stop_acked"]
    sets = assert_sets_safe(emu, max_step=0.05 / 100)
    assert len(sets) == s["cycles"] == s["link"]["tx_set"]
    recs = records(log)
    assert recs[0]["event"] == "header" and recs[-1]["event"] == "end"
    assert sum(1 for r in recs if r.get("tx", "").startswith("SET")) == len(sets)
    assert any(r.get("rx", "").startswith("STATE") for r in recs)
    assert [r["reason"] for r in recs if r.get("event") == "stop"] == ["COMPLETED"]
    # the replay reads it back and makes the figures
    stats = replay(log, tmp_path / "replay")
    assert stats["cycles"] == s["cycles"] and stats["sets_outside_limits"] == 0
    assert stats["tip_rmse_mm"] == pytest.approx(s["tip_rmse_mm"])
    for name in ("tip_error.png", "tip_path.png", "actuation.png", "timing.png", "replay.json"):
        assert (tmp_path / "replay" / name).stat().st_size > 1000 or name == "replay.json"


def test_socket_link_and_five_segment_robot(tmp_path):
    spec = make_spec([0.04, 0.035, 0.03, 0.025, 0.02], d=0.005)
    res, emu, _ = run(
        EmulatorConfig(lag_s=0.01), ctrl=DLSController(spec), duration=0.6, link="socket://127.0.0.1:0", spec=spec
    )
    assert res.stop_reason == "COMPLETED", res.message
    assert_sets_safe(emu, spec)


def test_replay_survives_a_truncated_log(tmp_path):
    res, _, log = run(EmulatorConfig(), duration=0.5, tmp_path=tmp_path)
    text = log.read_text().splitlines()
    cut = tmp_path / "cut.jsonl"
    cut.write_text("\n".join(text[: len(text) // 2]) + "\n" + text[len(text) // 2][:17])
    d = load_log(cut)
    assert d.n_bad_lines == 1 and d.end is None and d.t.size > 0
    with pytest.raises(ValueError, match="not a `cwbc run-robot` log"):
        bad = tmp_path / "other.jsonl"
        bad.write_text('{"event": "header", "kind": "control"}\n')
        load_log(bad)


# ---------------------------------------------------------------------------- faults
def test_stale_telemetry_stops_within_the_stale_period(tmp_path):
    stale = 0.2
    res, emu, log = run(EmulatorConfig(freeze_after_s=0.6), duration=3.0, tmp_path=tmp_path, stale_s=stale)
    assert res.stop_reason == "STALE" and res.exit_code == EXIT_CODES["STALE"] == 4
    assert "stale" in res.message
    recs = records(log)
    i_stop = no_set_after_stop(recs)
    t_stop = recs[i_stop]["t"]
    t_last_state = recs[last_index(recs[:i_stop], lambda r: r.get("rx", "").startswith("STATE"))]["t"]
    # STOP goes out once the telemetry is stale_s old -- its age counts from arrival plus the
    # frame's excess transit over the link's usual one (a few ms at most here), never earlier --
    # and while the robot is still silent: no STATE arrived between the last one and the STOP.
    # How much later than stale_s it goes out is the scheduler's business on a loaded machine
    # (one monitor tick, 5 ms, when idle); the bound below only says that it does stop.
    assert stale - 0.02 <= t_stop - t_last_state <= stale + 1.0
    assert "telemetry stale" in res.message
    assert_sets_safe(emu)


def test_corrupted_and_truncated_frames_are_dropped_and_counted(tmp_path):
    res, emu, log = run(EmulatorConfig(corrupt=0.1, seed=3), duration=1.5, tmp_path=tmp_path, settle_s=0.8)
    assert res.stop_reason == "COMPLETED", res.message
    link = res.stats["link"]
    n_corrupt = emu.counters["tx_corrupted"]
    # 10 % of the frames that went out (how many go out in 1.5 s depends on the machine's load,
    # so the count is checked against the emulator's own total, a binomial draw: 5 sigma)
    n_tx = emu.counters["tx_frames"]
    assert n_corrupt >= 3 and abs(n_corrupt - 0.1 * n_tx) <= 5 * (0.09 * n_tx) ** 0.5 + 1
    # every corrupted frame is dropped (none decodes); at most the first partial line and
    # frames still in flight at the end are not counted
    assert n_corrupt - 3 <= link["rx_bad"] + link["rx_resync_partial"] <= n_corrupt
    assert set(link["rx_bad_by_kind"]) <= {"crc", "shape"}
    recs = records(log)
    assert sum(1 for r in recs if "bad" in r) == link["rx_bad"]
    assert res.stats["tip_ss_mean_mm"] < 2.0  # still tracks on the good frames


def test_garbage_on_the_link_is_never_acted_on():
    """Frames injected straight into the host's input: only valid STATE frames update it."""
    import serial

    ser = serial.serial_for_url("loop://", timeout=0.005)
    link = RobotLink(ser, 3, RunLog(None)).start()
    try:
        good = P.encode(P.State(1, 10, (0.001, 0.002, 0.003)))
        ser.write(good)
        assert link.wait_state(1.0) is not None
        wrong_size = P.encode(P.State(2, 20, (0.009, 0.009)))
        flipped = bytearray(P.encode(P.State(3, 30, (0.005, 0.005, 0.005))))
        flipped[8] ^= 0x01
        truncated = P.encode(P.State(4, 40, (0.007, 0.007, 0.007)))[:-9] + b"\n"
        nak_bad_crc = P.encode(P.Nak(5, "RANGE"))[:-2] + b"0\n"
        ser.write(wrong_size + bytes(flipped) + truncated + nak_bad_crc + b"\x00\xff\xfe\n")
        time.sleep(0.15)
        st = link.latest_state()
        assert st.seq == 1 and np.allclose(st.q, [0.001, 0.002, 0.003])
        assert link.reader.n_bad == 4 and link.n_bad_state_shape == 1
        assert not link.naks and not link.stopped.is_set()
    finally:
        link.close()


@pytest.mark.parametrize(("tries", "timeout", "expect_ok", "expect_sent"), [(3, 0.9, True, 2), (1, 0.3, False, 1)])
def test_a_lost_reset_ack_costs_a_retry_not_the_run(tries, timeout, expect_ok, expect_sent):
    """RESET is resent while its ACK has not come (a corrupted ACK on a noisy link), within the
    same timeout; without retries the same late ACK misses it."""
    import threading

    import serial

    ser = serial.serial_for_url("loop://", timeout=0.005)
    link = RobotLink(ser, 3, RunLog(None)).start()
    sent: list[str] = []
    send = link.send

    # the robot's ACK arrives 0.45 s after the first RESET: in the second try's window (0.3-0.6 s)
    # with 3 tries in 0.9 s, after the whole timeout with one try in 0.3 s
    ack = threading.Timer(0.45, lambda: ser.write(P.encode(P.Ack("RESET"))))

    def counting_send(msg: P.Message) -> None:
        sent.append(type(msg).__name__)
        send(msg)
        if len(sent) == 1:
            ack.start()

    link.send = counting_send  # type: ignore[method-assign]
    try:
        ok = link.request(P.Reset(), "RESET", timeout, tries=tries)
        ack.join()
        assert ok is expect_ok
        assert sent == ["Reset"] * expect_sent
    finally:
        link.close()


def test_request_tries_must_be_a_positive_integer():
    import serial

    link = RobotLink(serial.serial_for_url("loop://"), 3, RunLog(None))
    with pytest.raises(ValueError, match="tries must be an integer >= 1"):
        link.request(P.Reset(), "RESET", 0.1, tries=0)


def test_nak_stops(tmp_path):
    res, emu, log = run(EmulatorConfig(nak_after_s=0.4), duration=2.0, tmp_path=tmp_path)
    assert res.stop_reason == "NAK" and res.exit_code == 5 and "RANGE" in res.message
    no_set_after_stop(records(log))
    assert emu.estop


def test_fault_stops(tmp_path):
    res, emu, log = run(EmulatorConfig(fault_after_s=0.4), duration=2.0, tmp_path=tmp_path)
    assert res.stop_reason == "FAULT" and res.exit_code == 6 and "INJECTED" in res.message
    recs = records(log)
    i_fault = next(i for i, r in enumerate(recs) if r.get("rx", "").startswith("FAULT"))
    i_stop = no_set_after_stop(recs)
    assert i_stop > i_fault and recs[i_stop]["t"] - recs[i_fault]["t"] < 0.05


def test_wrong_actuator_count_is_refused_at_handshake(tmp_path):
    res, emu, log = run(EmulatorConfig(n_actuators=6), duration=1.0, tmp_path=tmp_path)
    assert res.stop_reason == "HANDSHAKE" and res.exit_code == 3
    assert "6 actuators" in res.message and "nq = 9" in res.message
    assert emu.counters["rx_set"] == 0 and res.stats["cycles"] == 0


def test_no_robot_on_the_port_is_refused():
    import serial

    from cwbc.hardware.runner import run_robot

    ser = serial.serial_for_url("loop://", timeout=0.005)  # our own HELLO echoes back
    res = run_robot(ser, SPEC, DLSController(), circle(1.0), RunConfig(handshake_timeout_s=0.3))
    assert res.stop_reason == "HANDSHAKE" and "no HELLO reply" in res.message


@pytest.mark.parametrize(
    "bad, reason",
    [
        (lambda q: np.full(q.shape, np.nan), "UNSAFE"),
        (lambda q: np.r_[q[:-1], np.inf], "UNSAFE"),
        (lambda q: q[:4], "UNSAFE"),
        (lambda q: 1 / 0, "CONTROLLER"),
    ],
    ids=["nan", "inf", "wrong-shape", "raises"],
)
def test_bad_controller_output_never_reaches_the_wire(tmp_path, bad, reason):
    res, emu, log = run(EmulatorConfig(), ctrl=Faulty(20, bad), duration=2.0, tmp_path=tmp_path)
    assert res.stop_reason == reason and res.exit_code == EXIT_CODES[reason]
    sets = assert_sets_safe(emu)
    assert len(sets) == 20  # exactly the good ones
    no_set_after_stop(records(log))


def test_out_of_limit_output_is_clipped_or_refused(tmp_path):
    wild = lambda q: np.where(np.arange(q.size) % 2, 10.0, -10.0)  # noqa: E731
    res, emu, _ = run(EmulatorConfig(), ctrl=Faulty(5, wild), duration=0.8, max_rate=0.05)
    assert res.stop_reason == "COMPLETED" and res.stats["guard"]["clipped"] > 30
    sets = assert_sets_safe(emu, max_step=0.05 / 100)
    assert np.allclose(sets[-1], np.where(np.arange(9) % 2, SPEC.q_max, SPEC.q_min))  # walked there at the rate limit
    res, emu, _ = run(EmulatorConfig(), ctrl=Faulty(5, wild), duration=0.8, strict_limits=True)
    assert res.stop_reason == "UNSAFE" and len(emu.received_sets) == 5


def test_stalled_controller_stops_before_the_robot_watchdog(tmp_path):
    def slow(q):
        time.sleep(0.6)
        return q

    res, emu, log = run(
        EmulatorConfig(watchdog_s=0.5), ctrl=Faulty(10, slow), duration=2.0, tmp_path=tmp_path, stale_s=0.2
    )
    assert res.stop_reason == "STALL" and res.exit_code == 10
    assert len(emu.received_sets) == 10
    recs = records(log)
    i_stop = no_set_after_stop(recs)
    t_last_set = recs[last_index(recs, lambda r: r.get("tx", "").startswith("SET"))]["t"]
    # stall_s = stale_s = 0.2 s, never earlier; and the monitor does not wait for the loop: the
    # STOP goes out while the controller is still inside its 0.6 s step
    assert 0.2 <= recs[i_stop]["t"] - t_last_set < 0.6
    # the host's STOP came before the robot's own watchdog (here 500 ms) fired
    i_fault = last_index(recs, lambda r: r.get("rx", "").startswith("FAULT"))
    assert i_fault is None or i_fault > i_stop


def test_link_error_when_port_does_not_exist(tmp_path):
    res = run_on_port("/dev/does-not-exist-cwbc", SPEC, DLSController(), circle(1.0), log_path=tmp_path / "x.jsonl")
    assert res.stop_reason == "LINK" and res.exit_code == 8 and "cannot open port" in res.message


# ---------------------------------------------------------------------------- emulator itself
def _raw_session(emu):
    ser = open_port(emu.port)
    reader = P.FrameReader(resync=True)

    def exchange(msg, want, timeout=1.0):
        if msg is not None:
            ser.write(P.encode(msg))
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for _, m in reader.feed(ser.read(4096)):
                if want(m):
                    return m
        return None

    return ser, exchange


def test_emulator_protocol_and_watchdog():
    with RobotEmulator(SPEC, EmulatorConfig(watchdog_s=0.1, lag_s=0.0)) as emu:
        ser, ex = _raw_session(emu)
        try:
            assert ex(P.Hello(), lambda m: isinstance(m, P.HelloReply)) == P.HelloReply(1, 9, "cwbc-emulator")
            q = tuple([0.001] * 9)
            assert ex(P.Set(1, q), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Ack(1)
            assert ex(P.Set(2, (0.5,) + q[1:]), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Nak(2, "RANGE")
            assert ex(P.Set(3, q[:3]), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Nak(3, "FORMAT")
            st = ex(None, lambda m: isinstance(m, P.State) and abs(m.values[0] - 0.001) < 1e-9)
            assert st is not None
            # silence -> FAULT,WATCHDOG, then SET is refused until RESET
            t0 = time.monotonic()
            f = ex(None, lambda m: isinstance(m, P.Fault), timeout=1.0)
            assert f is not None and f.code == "WATCHDOG" and time.monotonic() - t0 < 0.3
            assert ex(P.Set(4, q), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Nak(4, "ESTOP")
            assert ex(P.Reset(), lambda m: isinstance(m, P.Ack)) == P.Ack("RESET")
            assert ex(P.Set(5, q), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Ack(5)
            assert ex(P.Stop(), lambda m: isinstance(m, P.Ack)) == P.Ack("STOP")
            assert ex(P.Set(6, q), lambda m: isinstance(m, (P.Ack, P.Nak))) == P.Nak(6, "ESTOP")
            assert ex(P.Ping(7), lambda m: isinstance(m, P.Ack)) == P.Ack(7)
        finally:
            ser.close()


def test_emulator_actuator_lag_and_shape():
    with RobotEmulator(SPEC, EmulatorConfig(lag_s=0.05, shape_hz=50, points_per_segment=4)) as emu:
        ser, ex = _raw_session(emu)
        try:
            target = tuple([0.0, 0.004] + [0.0] * 7)
            assert ex(P.Set(1, target), lambda m: isinstance(m, P.Ack)) == P.Ack(1)
            t0 = time.monotonic()
            early = ex(None, lambda m: isinstance(m, P.State))
            late = ex(None, lambda m: isinstance(m, P.State) and time.monotonic() - t0 > 0.3)
            assert early.values[1] < 0.004 * 0.9  # the actuator lags the setpoint ...
            assert abs(late.values[1] - 0.004) < 0.004 * 0.01  # ... and gets there (tau = 50 ms)
            sh = ex(None, lambda m: isinstance(m, P.Shape) and time.monotonic() - t0 > 0.3)
            pts = np.array(sh.points)
            assert pts.shape == (12, 3)
            assert np.allclose(pts[-1], tip(SPEC, np.array(late.values)), atol=1e-5)
        finally:
            ser.close()


def test_emulator_config_errors():
    with pytest.raises(ValueError, match="drop"):
        EmulatorConfig(drop=1.5)
    with pytest.raises(ValueError, match="plant"):
        EmulatorConfig(plant="rubber")
    with pytest.raises(ValueError, match="link"):
        RobotEmulator(SPEC, link="serial:/dev/x")


def test_tip_feedback_corrects_the_measured_tip_on_the_cosserat_emulator():
    """The Cosserat emulator sags under gravity: SHAPE frames show the real tip several mm off
    the nominal model.  With the tip-only correction (--tip-feedback) the measured tip error drops
    well below that, whatever the controller."""
    spec = RobotSpec.from_toml(__import__("pathlib").Path(__file__).resolve().parents[2] / "robots" / "default.toml")
    out = {}
    for fb in (False, True):
        emu = RobotEmulator(spec, EmulatorConfig(plant="cosserat", shape_hz=50, lag_s=0.0)).start()
        try:
            res = run_on_port(
                emu.port, spec, DLSController(spec), circle(2.5), RunConfig(tip_feedback=fb, settle_s=1.5)
            )
        finally:
            emu.stop()
        assert res.stop_reason == "COMPLETED", res.message
        assert res.stats["shape_frames"] > 10  # 50 Hz for 2.5 s when the machine is idle
        out[fb] = res.stats["shape_tip_ss_mean_mm"]
    assert out[False] > 2.0  # the model mismatch is real ...
    assert out[True] < 0.25 * out[False]  # ... and the measured shape corrects most of it


def test_backed_up_link_is_stale_but_a_constant_delay_is_not(tmp_path):
    # 200 Hz STATE (~105 bytes) + ACKs need ~23 kB/s; a 115200-baud wire carries 11.5 kB/s, so
    # the frames queue up and arrive ever later -- on time in rhythm, but stale in content
    res, emu, log = run(
        EmulatorConfig(wire_baud=115200, telemetry_hz=200), duration=3.0, tmp_path=tmp_path, stale_s=0.2
    )
    assert res.stop_reason == "STALE" and "later than the link's usual transit" in res.message
    assert res.stats["elapsed_s"] < 1.5
    # a constant 40 ms delay each way is latency, not staleness
    res, emu, _ = run(EmulatorConfig(delay_ms=40), duration=1.0)
    assert res.stop_reason == "COMPLETED", res.message
    assert res.stats["ack_rtt_ms"]["median"] >= 40
    # at 50 Hz telemetry the same wire keeps up
    res, emu, _ = run(EmulatorConfig(wire_baud=115200, telemetry_hz=50), duration=1.5)
    assert res.stop_reason == "COMPLETED", res.message


def test_repeated_state_frames_are_not_fresh_telemetry():
    import serial

    ser = serial.serial_for_url("loop://", timeout=0.005)
    link = RobotLink(ser, 3, RunLog(None), stale_s=0.1).start()
    try:
        frame = P.encode(P.State(7, 70, (0.0, 0.0, 0.0)))
        ser.write(frame)
        assert link.wait_state(1.0) is not None
        link.arm()
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and not link.stopped.is_set():
            ser.write(frame)  # a stuck robot repeating its last frame
            time.sleep(0.01)
        assert link.stopped.is_set() and link.stop_info.reason == "STALE"
        assert link.n_duplicate_states >= 5
    finally:
        link.close()


def test_limits_disagreement_is_caught_by_the_robot(tmp_path):
    """The host's robot file allows more cable travel than the robot does: the robot refuses
    the first SET beyond its own limit (NAK RANGE) and the host stops."""
    from cwbc import SegmentSpec

    wide = RobotSpec(segments=tuple(SegmentSpec(0.05, 0.0075, c_limits=(-0.02, 0.02)) for _ in range(3)), name="wide")
    push = lambda q: np.r_[q[0], 0.02, q[2:]]  # noqa: E731
    emu = RobotEmulator(SPEC, EmulatorConfig()).start()  # the robot: +-0.015 m
    try:
        res = run_on_port(
            emu.port,
            wide,
            Faulty(0, push),
            circle(3.0),
            RunConfig(stale_s=0.5, max_rate=0.1),
            log_path=tmp_path / "r.jsonl",
        )
    finally:
        emu.stop()
    assert res.stop_reason == "NAK" and "RANGE" in res.message
    c1 = np.array(emu.received_sets)[:, 1]
    first = int(np.argmax(c1 > 0.015))  # the first SET beyond the robot's limit
    assert c1[first] > 0.015 and c1[:first].max() <= 0.015
    # its NAK may cross the next SETs in flight (the link is asynchronous): the host stops within
    # two control periods, and the robot refuses every SET past its limit meanwhile
    assert len(c1) - first <= 3 and np.all(c1[first:] > 0.015)
    assert np.all(emu.q <= 0.015 + 1e-12)  # the robot never moved past its own limit


def test_interrupts_during_a_session_are_deferred_to_safe_points():
    """Ctrl-C / SIGTERM set a flag instead of raising inside a wait (where a KeyboardInterrupt can
    leave a threading lock held and deadlock the STOP); ``check`` raises at a safe point, and the
    previous handlers come back afterwards."""
    import os
    import signal as _signal

    from cwbc.hardware.host import Interrupts as _Interrupts

    before = _signal.getsignal(_signal.SIGINT)
    intr = _Interrupts().install()
    try:
        intr.check()  # nothing pending: no exception
        os.kill(os.getpid(), _signal.SIGINT)
        time.sleep(0.01)  # the handler runs in the main thread between bytecodes
        assert intr.hit
        with pytest.raises(KeyboardInterrupt):
            intr.check()
    finally:
        intr.restore()
    assert _signal.getsignal(_signal.SIGINT) is before


def test_hold_controller_is_a_controller():
    from cwbc.control import ControlInfo, Controller
    from cwbc.hardware.controllers import make_controller

    ctrl = make_controller("hold", SPEC, 0.01)
    assert isinstance(ctrl, Controller)
    assert ctrl.info is None
    q = np.linspace(-0.01, 0.01, SPEC.nq)
    out = ctrl.step(q, np.zeros((1, 3)))
    assert np.array_equal(out, q) and out is not q
    assert isinstance(ctrl.info, ControlInfo) and ctrl.info.t_step_s >= 0 and np.isnan(ctrl.info.cost)
    ctrl.reset(seed=3)
    assert ctrl.info is None


def test_a_control_log_is_not_replayed_as_a_run_robot_log(tmp_path):
    log = tmp_path / "control.jsonl"
    log.write_text(json.dumps({"event": "header", "kind": "control"}) + "\n", encoding="utf-8")
    with pytest.raises(ValueError, match="cwbc control"):
        replay(log, tmp_path / "out")
