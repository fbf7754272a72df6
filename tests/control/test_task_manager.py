"""Task manager: command parsing, validated and logged changes, mode composition, rate-limited
transitions, and the invariants (hypothesis): no command step beyond the rate limit, no command
outside the bounds, no bound outside the hardware limits."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cwbc import RobotSpec
from cwbc.control import MPPI, CostWeights, MPPIConfig
from cwbc.control.task_manager import Command, ManagedController, ModeSettings, TaskManager
from cwbc.teleop.commands import KeyState, command_from_json, key_command, parse_command, submit_text

from ..conftest import SPECS

SPEC = RobotSpec.default()
DT = 0.05


def test_parse_text_and_json_round_trip():
    for text in [
        "mode balanced",
        "mode clearance,advance",
        "enable directional 1 0 0",
        "enable segment-free 2",
        "enable segment-stiff 1,3",
        "disable advance",
        "toggle clearance",
        "set w_tip=200 clearance=0.03",
        "jog 2 c1 +3",
        "home",
        "quit",
    ]:
        cmd = parse_command(text)
        t, back = command_from_json(json.dumps({**cmd.to_json(), "t": 1.5}))
        assert t == 1.5
        assert back.describe() == cmd.describe(), text
    assert parse_command("  # only a comment").action == "noop"
    assert parse_command("jog 2 c1 +3").segment == 1 and parse_command("jog 2 c1 +3").axis == 1
    assert command_from_json('{"text": "enable clearance"}')[1].modes == ("clearance",)


@pytest.mark.parametrize(
    "text, match",
    [
        ("enable warp", "unknown mode"),
        ("enable directional", "direction"),
        ("enable segment-free 0", "numbered from 1"),
        ("set w_tip", "NAME=VALUE"),
        ("jog 1 c9 +1", "axis"),
        ("fly away", "unknown command"),
        ("key @", "keyboard map"),
        ("enable balanced", "balanced"),
    ],
)
def test_parse_errors_name_the_problem(text, match):
    with pytest.raises(ValueError, match=match):
        parse_command(text)


@pytest.mark.parametrize(
    "obj, match",
    [
        ("[1]", "JSON object"),
        ('{"mode": "x"}', '"cmd"'),
        ("{nope", "not valid JSON"),
        ('{"cmd": "jog", "segment": 0, "axis": "c1"}', "segment"),
        ('{"cmd": "mode", "modes": [], "extra": 1}', "unknown field"),
    ],
)
def test_json_errors(obj, match):
    with pytest.raises(ValueError, match=match):
        command_from_json(obj)


def test_keyboard_map_selects_segments_and_toggles_modes():
    ks = KeyState()
    assert key_command("2", ks) is None and ks.segment == 1
    jog = key_command("w", ks)
    assert (jog.action, jog.segment, jog.axis, jog.steps) == ("jog", 1, 1, 1.0)
    assert key_command("c", ks).describe() == "toggle clearance"
    assert key_command("S", ks).segments == (1,)
    assert key_command("~", ks) is None


def test_changes_are_validated_and_logged_with_time():
    seen = []
    tm = TaskManager(SPEC, dt=DT, on_change=seen.append)
    ok = submit_text(tm, "enable clearance", t=0.5)
    bad_w = submit_text(tm, "set w_tip=-1", t=0.6)
    bad_b = submit_text(tm, "bounds " + ",".join(["-0.1"] * 9) + " " + ",".join(["0.1"] * 9), t=0.7)
    bad_seg = submit_text(tm, "enable segment-free 4", t=0.8)
    assert ok.accepted and ok.t == 0.5 and ok.modes == ("clearance",)
    assert not bad_w.accepted and ">= 0" in bad_w.reason
    assert not bad_b.accepted and "outside its limits" in bad_b.reason
    assert not bad_seg.accepted and "segments 1..3" in bad_seg.reason
    assert [c.t for c in tm.history] == [0.5, 0.6, 0.7, 0.8] == [c.t for c in seen]
    assert tm.modes == ("clearance",)  # rejected changes leave the state alone
    assert tm.base_weights.w_tip == 100.0


def _settle(tm, n=40):
    for _ in range(n):
        out = tm.update()
    return out


def test_modes_compose():
    s = ModeSettings()
    w0 = CostWeights()
    tm = TaskManager(SPEC, w0, s, dt=DT)
    tm.enable("clearance")
    tm.enable("advance")
    tm.enable("directional", direction=[0, 0, 2])
    w, lo, hi = _settle(tm)
    assert w.clearance == pytest.approx(w0.clearance + s.clearance_extra)
    assert w.w_obs == pytest.approx(w0.w_obs * s.clearance_obs_scale)
    assert w.w_tip == pytest.approx(w0.w_tip * s.advance_tip_scale)
    assert w.w_shape == pytest.approx(w0.w_shape * s.advance_shape_scale)
    M = np.array(w.tip_metric)
    assert np.allclose(M, np.diag([s.directional_across, s.directional_across, s.directional_along]))
    assert np.array_equal(lo, SPEC.q_min) and np.array_equal(hi, SPEC.q_max)
    assert tm.mode_label.startswith("clearance+advance+directional")
    tm.set_modes("balanced")
    w, lo, hi = _settle(tm)
    assert w == w0 and tm.modes == ()


def test_segment_free_and_stiff():
    s = ModeSettings()
    base_lo, base_hi = 0.5 * SPEC.q_min, 0.5 * SPEC.q_max
    tm = TaskManager(SPEC, dt=DT, base_bounds=(base_lo, base_hi))
    q = SPEC.zero()
    q[3:6] = [0.004, 0.002, -0.001]
    tm.enable("segment-stiff", q=q, segments=[1])
    tm.enable("segment-free", segments=[2])
    w, lo, hi = _settle(tm, 200)
    assert w.segment_shape_scale == (1.0, s.stiff_shape_scale, s.free_shape_scale)
    half = 0.5 * s.stiff_range_fraction * (SPEC.q_max[3:6] - SPEC.q_min[3:6])
    assert np.allclose(lo[3:6], np.maximum(base_lo[3:6], q[3:6] - half))
    assert np.allclose(hi[3:6], np.minimum(base_hi[3:6], q[3:6] + half))
    assert np.array_equal(lo[6:], SPEC.q_min[6:]) and np.array_equal(hi[6:], SPEC.q_max[6:])  # free: hardware limits
    assert np.array_equal(lo[:3], base_lo[:3])
    with pytest.raises(ValueError, match="free and stiff"):
        tm.enable("segment-free", segments=[1])
    tm.disable("segment-stiff")
    assert tm.modes == ("segment-free",)


def test_transitions_are_gradual():
    s = ModeSettings(transition_time=0.5)
    tm = TaskManager(SPEC, settings=s, dt=DT)
    tm.reset(SPEC.zero())
    tm.enable("advance")
    w_tips = [tm.update()[0].w_tip for _ in range(12)]
    assert np.all(np.diff(w_tips) >= -1e-12)
    assert w_tips[0] < 300 and w_tips[9] == pytest.approx(300)  # 0.5 s = 10 steps
    # bounds narrowing: each bound moves at most one step cap per step
    tm2 = TaskManager(SPEC, settings=s, dt=DT)
    tm2.reset(np.full(9, 0.012).clip(SPEC.q_min, SPEC.q_max))
    tm2.submit(Command("bounds", q_min=tuple(0.2 * SPEC.q_min), q_max=tuple(0.2 * SPEC.q_max)))
    prev = tm2.bounds
    for _ in range(100):
        _, lo, hi = tm2.update()
        assert np.abs(lo - prev[0]).max() <= tm2.step_cap + 1e-12
        assert np.abs(hi - prev[1]).max() <= tm2.step_cap + 1e-12
        prev = (lo, hi)
    assert np.allclose(prev[0], 0.2 * SPEC.q_min) and np.allclose(prev[1], 0.2 * SPEC.q_max)


def test_speed_caps_per_mode():
    s = ModeSettings()
    tm = TaskManager(SPEC, settings=s, dt=DT)
    assert tm.step_cap == pytest.approx(s.balanced_speed * s.rate_limit * DT)
    tm.enable("advance")
    _settle(tm)
    assert tm.step_cap == pytest.approx(s.advance_speed * s.rate_limit * DT)
    tm.enable("clearance")
    _settle(tm)
    assert tm.step_cap == pytest.approx(min(s.advance_speed, s.clearance_speed) * s.rate_limit * DT)


def test_filter_rejects_non_finite():
    tm = TaskManager(SPEC, dt=DT)
    tm.reset(SPEC.zero())
    with pytest.raises(ValueError, match="finite"):
        tm.filter(np.full(9, np.nan))
    with pytest.raises(ValueError, match="9 finite"):
        tm.filter(np.zeros(3))


def test_settings_validation():
    with pytest.raises(ValueError, match="balanced_speed"):
        ModeSettings(balanced_speed=1.5)
    with pytest.raises(ValueError, match="rate_limit"):
        ModeSettings(rate_limit=0)
    with pytest.raises(ValueError, match="needs arguments"):
        TaskManager(SPEC, modes=["directional"])
    with pytest.raises(ValueError, match="unknown mode"):
        TaskManager(SPEC, modes=["turbo"])


# --------------------------------------------------------------------------- property tests
_MODE_TEXTS = st.sampled_from(
    [
        "mode balanced",
        "enable clearance",
        "enable advance",
        "disable clearance",
        "toggle advance",
        "enable directional 1 0 0",
        "enable directional 0.3 -1 0.2",
        "disable directional",
        "enable segment-free 1",
        "enable segment-free 3",
        "disable segment-free",
        "enable segment-stiff 2",
        "enable segment-stiff 1,2",
        "disable segment-stiff",
        "set w_tip=50",
        "set w_shape=-1",
        "set clearance=0.03",
        "bounds " + ",".join(f"{v:g}" for v in 0.5 * SPEC.q_min) + " " + ",".join(f"{v:g}" for v in 0.5 * SPEC.q_max),
        "bounds " + ",".join(f"{v:g}" for v in SPEC.q_min) + " " + ",".join(f"{v:g}" for v in SPEC.q_max),
        "bounds " + ",".join(["-1"] * 9) + " " + ",".join(["1"] * 9),
        "enable segment-free 2",
        "enable warp",
    ]
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    events=st.lists(st.tuples(st.integers(0, 59), _MODE_TEXTS), max_size=12),
    raw_seed=st.integers(0, 2**32 - 1),
    amp=st.sampled_from([1e-4, 3e-3, 0.2]),
    q0=st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9),
    rate=st.sampled_from([0.01, 0.05, 0.2]),
    base=st.booleans(),
)
def test_mode_changes_never_jump_or_leave_the_limits(events, raw_seed, amp, q0, rate, base):
    spec = SPEC
    q0 = np.asarray(q0) * spec.q_max  # anywhere inside the hardware limits
    # controller outputs: anything, also far outside the limits (amp 0.2 m)
    raw = q0 + np.random.default_rng(raw_seed).normal(0.0, amp, size=(60, 9)).cumsum(axis=0) / 3
    bb = (0.3 * spec.q_min, 0.3 * spec.q_max) if base else None
    tm = TaskManager(spec, settings=ModeSettings(rate_limit=rate), dt=DT, base_bounds=bb)
    tm.reset(q0)
    rate_step = rate * DT
    prev = q0.copy()
    by_step: dict[int, list[str]] = {}
    for k, text in events:
        by_step.setdefault(k, []).append(text)
    for k in range(60):
        for text in by_step.get(k, []):
            submit_text(tm, text, t=k * DT, q=prev)
        _, lo, hi = tm.update(k * DT)
        assert np.all(lo >= spec.q_min) and np.all(hi <= spec.q_max) and np.all(lo <= hi)
        out = tm.filter(np.asarray(raw[k]))
        assert np.all(np.abs(out - prev) <= rate_step + 1e-12), "a command jumped beyond the rate limit"
        assert np.all(out >= lo - 1e-15) and np.all(out <= hi + 1e-15), "a command left the bounds in effect"
        assert np.all(out >= spec.q_min) and np.all(out <= spec.q_max), "a command left the hardware limits"
        prev = out


@pytest.mark.parametrize("name", ["default", "one"])
def test_managed_mppi_keeps_the_invariants_through_mode_changes(name):
    spec = SPECS[name]
    ctrl = MPPI(spec, MPPIConfig(samples=64, seed=3), CostWeights())
    tm = TaskManager(spec, dt=DT)
    mc = ManagedController(ctrl, tm)
    rng = np.random.default_rng(7)
    script = {
        3: "enable advance",
        10: "enable clearance",
        15: "enable segment-stiff 1",
        22: "mode balanced",
        28: "enable directional 0 1 0",
        33: "enable segment-free 1",
    }
    q = spec.zero()
    prev = q.copy()
    target = rng.uniform(0.6 * spec.q_min, 0.6 * spec.q_max)
    from cwbc.model import backbone

    x_ref = backbone(spec, target, 10)
    for k in range(40):
        if k in script:
            assert submit_text(tm, script[k], t=k * DT, q=q).accepted
        q = mc.step(q, x_ref[-1], shape_ref=x_ref)
        assert np.all(np.abs(q - prev) <= tm.max_step + 1e-12)
        spec.check(q, "q")
        prev = q


def test_managed_controller_in_the_simulation_runner():
    from cwbc.sim import SimConfig, get_scenario, run_trial

    setup = get_scenario("reaching").trial(SPEC, np.random.default_rng(0), 2.0)
    mc = ManagedController(MPPI(SPEC, MPPIConfig(seed=0), CostWeights()), TaskManager(SPEC, dt=DT))
    res = run_trial(SPEC, setup, mc, config=SimConfig(check_reachability=False))
    assert res.metrics["final_tip_error_m"] < 2e-3 and res.metrics["final_shape_error_m"] < 2e-3
    assert np.abs(np.diff(res.arrays["q_cmd"], axis=0)).max() <= mc.manager.max_step + 1e-12


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    events=st.lists(st.tuples(st.integers(0, 29), _MODE_TEXTS), max_size=8),
    seed=st.integers(0, 10_000),
    target=st.lists(st.floats(-0.9, 0.9), min_size=9, max_size=9),
)
def test_mppi_under_random_mode_changes_never_jumps_or_leaves_the_limits(events, seed, target):
    from cwbc.model import backbone

    ctrl = MPPI(SPEC, MPPIConfig(samples=48, seed=seed), CostWeights())
    tm = TaskManager(SPEC, dt=DT)
    mc = ManagedController(ctrl, tm)
    x_ref = backbone(SPEC, np.asarray(target) * SPEC.q_max, 10)
    by_step: dict[int, list[str]] = {}
    for k, text in events:
        by_step.setdefault(k, []).append(text)
    q = SPEC.zero()
    for k in range(30):
        for text in by_step.get(k, []):
            submit_text(tm, text, t=k * DT, q=q)
        q_new = mc.step(q, x_ref[-1], shape_ref=x_ref)
        assert np.all(np.abs(q_new - q) <= tm.max_step + 1e-12)
        lo, hi = tm.bounds
        assert np.all(q_new >= lo - 1e-15) and np.all(q_new <= hi + 1e-15)
        SPEC.check(q_new, "q")
        q = q_new
