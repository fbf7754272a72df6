"""Tele-operated shape tracking: virtual robot, operators, complexity and efficiency, the
`teleop` scenario through the simulation runner, the live loop, and the scripted mode study
(clearance raises the obstacle distance, advance shortens the time to target)."""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from cwbc import RobotSpec
from cwbc.control import MPPI, Command, CostWeights, MPPIConfig, TaskManager
from cwbc.model import backbone
from cwbc.plant import NominalPlant
from cwbc.sim import SimConfig, run_trial, simulate
from cwbc.sim.scenarios import teleop_trial
from cwbc.sim.teleop_report import replay_control
from cwbc.teleop import (
    ERROR_RESOLUTION,
    JsonLinesOperator,
    LiveConfig,
    RandomOperator,
    ScriptOperator,
    VirtualRobot,
    command_complexity,
    load_control_log,
    motion_report,
    parse_script,
    run_control,
    virtual_trajectory,
)

ROOT = Path(__file__).resolve().parents[2]
SPEC = RobotSpec.default()
L = sum(s.l0 for s in SPEC.segments)


def test_virtual_robot_jogs_at_limited_speed_and_stays_in_limits():
    vr = VirtualRobot(SPEC, speed=0.02)
    vr.apply(Command("jog", segment=1, axis=1, steps=4))  # 4 x 0.5 mm of c1, segment 2
    assert vr.target[4] == pytest.approx(2e-3)
    vr.advance(0.05)
    assert vr.q[4] == pytest.approx(1e-3)  # 0.02 m/s x 0.05 s
    vr.advance(0.5)
    assert vr.q[4] == pytest.approx(2e-3)
    vr.apply(Command("jog", segment=0, axis=0, steps=1000))
    assert vr.target[0] == SPEC.q_max[0]
    vr.apply(Command("home"))
    assert np.all(vr.target == 0)
    with pytest.raises(ValueError, match="does not exist"):
        vr.apply(Command("jog", segment=5, axis=1, steps=1))
    with pytest.raises(ValueError, match="speed"):
        VirtualRobot(SPEC, speed=0)


def test_complexity_terms_on_known_sequences():
    dt = 0.05
    x = backbone(SPEC, SPEC.zero(), 10)
    idle = np.broadcast_to(x, (20, *x.shape))
    c = command_complexity(idle, dt, L)
    assert c["C"] == pytest.approx(1.0) and c["Lambda"] == 0 and c["Theta"] == 0
    # a rigid translation back and forth along x: path length 2 * 0.03 m, one reversal
    s = np.concatenate([np.linspace(0, 0.03, 11), np.linspace(0.03, 0, 11)[1:]])
    seq = x[None] + s[:, None, None] * np.array([1.0, 0, 0])
    c = command_complexity(seq, dt, L)
    assert c["Lambda"] == pytest.approx(0.06 / L)
    assert c["Theta"] == pytest.approx(1.0)  # one half turn
    # the base is fixed: a translation rotates only the first chord (1 of 30), a little
    assert 0 < c["Kappa"] < 0.05
    fast = command_complexity(seq[::2], dt, L)  # the same path in half the time
    assert fast["Rho"] > 1.9 * c["Rho"] and fast["Lambda"] == pytest.approx(c["Lambda"])
    # bending rotates the tangents: Kappa > 0
    q = SPEC.zero()
    q[1] = 0.01
    bend = backbone(SPEC, np.linspace(0, 1, 10)[:, None] * q, 10)
    assert command_complexity(bend, dt, L)["Kappa"] > 0.01
    with pytest.raises(ValueError, match="shape_seq"):
        command_complexity(np.zeros((1, 30, 3)), dt, L)


def test_eta_is_floored_at_the_sensing_resolution_and_says_so():
    """Below the 0.1 mm resolution eta stops telling controllers apart (it is 1 / (res C));
    above it, a twice larger error halves eta."""
    from cwbc.teleop import ERROR_RESOLUTION, teleop_metrics

    dt, L = 0.05, 0.2
    seq = np.zeros((20, 3, 3))
    seq[:, -1, 0] = np.linspace(0, 0.02, 20)  # a tip moving 2 cm
    arrays = {"shape_ref": seq, "dt": np.array(dt)}
    C = command_complexity(seq, dt, L)["C"]
    tiny = [teleop_metrics(arrays, {"final_tip_error_m": e, "final_shape_error_m": e}, L) for e in (1e-5, 5e-5)]
    assert [m["eta"] for m in tiny] == [pytest.approx(1 / (ERROR_RESOLUTION * C))] * 2
    assert [m["eta_floored"] for m in tiny] == [1.0, 1.0] and tiny[1]["eta_error_m"] == pytest.approx(5e-5)
    big = [teleop_metrics(arrays, {"final_tip_error_m": e, "final_shape_error_m": e}, L) for e in (1e-3, 2e-3)]
    assert big[0]["eta"] == pytest.approx(2 * big[1]["eta"]) and big[0]["eta_floored"] == 0.0


def test_random_operator_is_seeded_and_stays_inside():
    a = RandomOperator(SPEC, np.random.default_rng(5), 10.0)
    b = RandomOperator(SPEC, np.random.default_rng(5), 10.0)
    c = RandomOperator(SPEC, np.random.default_rng(6), 10.0)
    assert a.script() == b.script() != c.script()
    assert a.items and max(t for t, _ in a.items) <= 10.0 - a.model.hold_end
    traj = virtual_trajectory(SPEC, a.items, 10.0)
    assert np.all(traj.q <= SPEC.q_max * a.model.stay_fraction + 1e-12)
    assert np.all(traj.q >= SPEC.q_min * a.model.stay_fraction - 1e-12)
    back = ScriptOperator(text=a.script())
    assert [cmd.describe() for _, cmd in back.items] == [cmd.describe() for _, cmd in a.items]


def test_script_parsing_errors_name_the_line():
    with pytest.raises(ValueError, match="line 2: expected 'TIME COMMAND'"):
        parse_script("0.1 home\nhome\n")
    with pytest.raises(ValueError, match="line 2: times must not decrease"):
        parse_script("1.0 home\n0.5 home\n")
    with pytest.raises(ValueError, match="line 1: unknown mode"):
        parse_script("0 enable warp\n")
    op = ScriptOperator(text="# c\n0.0 enable clearance\n0.2 jog 1 c1 +2\n")
    assert op.poll(0.1)[0].describe() == "enable clearance"
    assert op.poll(0.1) == [] and op.poll(0.2)[0].action == "jog"
    assert [c.action for _, c in op.without_modes().items] == ["jog"]


def test_json_lines_operator_schedules_and_reports_errors():
    stream = io.StringIO('{"cmd": "enable", "mode": "clearance"}\nnot json\n{"t": 0.5, "text": "jog 2 c1 +1"}\n')
    op = JsonLinesOperator(stream, quit_on_eof=True)
    deadline = time.monotonic() + 5
    while not op.eof and time.monotonic() < deadline:
        time.sleep(0.01)
    assert op.eof
    first = op.poll(0.0)
    assert [c.describe() for c in first] == ["enable clearance", "quit"]
    assert [c.action for c in op.poll(0.5)] == ["jog"]
    errs = op.take_errors()
    assert len(errs) == 1 and errs[0][0] == 2 and "JSON" in errs[0][1]


class _Spy:
    """Records what the controller is shown; holds the actuation."""

    class config:
        dt = 0.05
        horizon = 10
        points_per_segment = 10

    def __init__(self):
        self.tip_refs, self.shape_refs = [], []
        self.info = None

    def reset(self, seed=None):
        pass

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        self.tip_refs.append(np.array(tip_ref))
        self.shape_refs.append(np.array(shape_ref))
        return np.asarray(q)


def test_controller_sees_only_the_present_virtual_shape():
    setup = teleop_trial(SPEC, np.random.default_rng(1), 4.0)
    spy = _Spy()
    res = run_trial(SPEC, setup, spy, config=SimConfig(check_reachability=False))
    t_k = 0.05 * np.arange(len(spy.tip_refs))
    assert np.allclose(np.stack(spy.tip_refs), setup.reference.positions(t_k))
    assert np.allclose(np.stack(spy.shape_refs), setup.shape_reference.backbones(SPEC, t_k, 10))
    assert res.arrays["shape_ref"].shape == (80, 30, 3) and res.arrays["tip_ref"].shape == (80, 3)
    assert "eta" in res.metrics and "complexity_C" in res.metrics


def test_teleop_scenario_under_2mm_and_eta_in_summary(tmp_path):
    res = simulate(SPEC, "teleop", n_trials=2, seed=0, out=tmp_path, config=SimConfig(duration=6.0), gif=False)[0]
    for r in res.trials:
        assert r.metrics["final_tip_error_m"] < 2e-3 and r.metrics["final_shape_error_m"] < 2e-3
        assert r.metrics["complexity_C"] > 1
        e = max(0.5 * (r.metrics["final_tip_error_m"] + r.metrics["final_shape_error_m"]), ERROR_RESOLUTION)
        assert r.metrics["eta"] == pytest.approx(1 / (e * r.metrics["complexity_C"]))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary["eta"]["per_trial"]) == 2 and "complexity_C" in summary["definitions"]
    assert summary["aggregate"]["eta"]["n"] == 2
    assert (tmp_path / "efficiency.png").stat().st_size > 1000
    with np.load(tmp_path / "trial_000.npz") as z:
        assert z["shape_ref"].shape == (120, 30, 3) and z["tip_ref"].shape == (120, 3)


def _session(script, obstacles=(), speed=0.02, log=None, duration=None):
    ctrl = MPPI(SPEC, MPPIConfig(seed=0), CostWeights())
    tm = TaskManager(SPEC, CostWeights(), dt=0.05)
    return run_control(
        SPEC,
        NominalPlant(SPEC),
        ScriptOperator(text=script),
        ctrl,
        tm,
        LiveConfig(realtime=False, obstacles=obstacles, virtual_speed=speed, duration=duration),
        log,
    )


def test_live_loop_script_log_and_replay(tmp_path):
    log = tmp_path / "s.jsonl"
    res = _session("0.2 jog 2 c1 +6\n0.5 enable advance\n0.6 set w_shape=-3\n1.0 jog 3 c2 -4\n", log=log)
    s = res.stats
    assert s["stop_reason"] == "COMPLETED" and s["cycles"] == 60  # 1.0 s + 2 s settle
    assert s["final_tip_error_m"] < 2e-3 and s["final_shape_error_m"] < 2e-3
    assert s["commands_outside_limits"] == 0 and s["max_command_step_m"] <= s["rate_limit_per_step_m"] + 1e-12
    rejected = [c for c in res.changes if not c.accepted]
    assert len(rejected) == 1 and "set w_shape=-3" in rejected[0].text
    header, spec, a, commands, end = load_control_log(log)
    assert header["kind"] == "control" and end is not None
    assert a["shape_ref"].shape == (60, 30, 3) and len(commands) == 4
    assert [c["t"] for c in commands] == pytest.approx([0.2, 0.5, 0.6, 1.0])
    stats = replay_control(log, tmp_path / "replay", gif=False)
    assert {Path(f).name for f in stats["figures"]} == {"errors.png", "actuation.png", "snapshots.png"}
    rep = motion_report(res.arrays, res.changes)
    assert [r["modes"] for r in rep] == ["balanced", "advance"]
    assert all(r["time_to_target_s"] is not None for r in rep)


def test_live_loop_stops_on_quit_and_keeps_the_log(tmp_path):
    res = _session("0.2 jog 1 c2 +2\n0.4 quit\n", log=tmp_path / "q.jsonl", duration=5.0)
    assert res.stop_reason == "QUIT" and res.arrays["t"].size == 8
    assert load_control_log(tmp_path / "q.jsonl")[4]["stop_reason"] == "QUIT"


MODES_SCRIPT = (ROOT / "examples" / "teleop_modes.txt").read_text()
MODES_OBSTACLE = (((0.045, 0.0, 0.10), 0.01),)


@pytest.mark.slow
def test_scripted_clearance_and_advance_are_measurable():
    """The README numbers: examples/teleop_modes.txt with a sphere, fast operator (0.2 m/s)."""
    res = _session(MODES_SCRIPT, MODES_OBSTACLE, speed=0.2)
    rep = motion_report(res.arrays, res.changes)
    by = {(r["t_s"], r["modes"]): r for r in rep}
    bal, clr = by[(0.5, "balanced")], by[(4.5, "clearance")]
    assert clr["min_clearance_m"] > bal["min_clearance_m"] + 0.005  # 21.0 -> 31.0 mm
    assert bal["min_clearance_m"] >= 0.0205
    adv_bal, adv = by[(8.5, "balanced")], by[(12.5, "advance")]
    assert adv["time_to_target_s"] < 0.8 * adv_bal["time_to_target_s"]  # 0.35 -> 0.20 s
    assert res.stats["commands_outside_limits"] == 0
    assert res.stats["max_command_step_m"] <= res.stats["rate_limit_per_step_m"] + 1e-12


def test_clearance_mode_raises_the_obstacle_distance():
    """The first half of the mode study, fast: the same approach without and with clearance."""
    script = "0.3 jog 1 c1 +12\n1.5 home\n2.0 enable clearance\n2.3 jog 1 c1 +12\n"
    res = _session(script, MODES_OBSTACLE, speed=0.2, duration=3.5)
    rep = motion_report(res.arrays, res.changes)
    assert rep[0]["modes"] == "balanced" and rep[2]["modes"] == "clearance"
    assert rep[2]["min_clearance_m"] > rep[0]["min_clearance_m"] + 0.005
    assert math.isfinite(res.stats["min_clearance_m"])


def test_live_3d_view_draws_off_screen():
    import matplotlib

    matplotlib.use("Agg")
    from cwbc.teleop import LiveView

    view = LiveView(MODES_OBSTACLE, require_display=False)
    ctrl = MPPI(SPEC, MPPIConfig(seed=0, samples=64), CostWeights())
    run_control(
        SPEC,
        NominalPlant(SPEC),
        ScriptOperator(text="0.1 jog 1 c1 +4\n"),
        ctrl,
        TaskManager(SPEC),
        LiveConfig(realtime=False, duration=0.5),
        display=view,
    )
    assert view.frames >= 2
    view.close()
