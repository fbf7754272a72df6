"""Navigation trials: configuration, the operator's route knowledge, the joystick operator model,
the rigid-wall rule, and short end-to-end trials with their result files (against geometry and
invariants, not against recorded numbers)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from cwbc.broncho import make_airway
from cwbc.broncho.insertion import ContactMonitor, InsertionStage, Trail
from cwbc.broncho.navigation import (
    TASK_SETTINGS,
    AirwayPlant,
    InsertionPolicy,
    JoystickOperator,
    JoystickParams,
    NavigationConfig,
    Observation,
    RouteGuide,
    ShapeCorrectedModel,
    navigate_target,
    paired,
    resolve_targets,
    run_navigation,
    study_from_dirs,
    study_table,
    summarize,
    with_extension_limit,
)
from cwbc.broncho.navigation.assisted import _centring, _curve_at, _follow_reference, _heading_reference
from cwbc.broncho.navigation.config import _min_lead
from cwbc.broncho.navigation.joystick import _tangent_jacobian
from cwbc.broncho.navigation.plant import _wall_blocks
from cwbc.broncho.navigation.safety import _clearance_gradient, _shield
from cwbc.broncho.navigation.study import _setup
from cwbc.control import ModeSettings
from cwbc.model import backbone
from cwbc.robot import RobotSpec

from .conftest import make_spec, random_q

#: A cheap trial: few samples, small images, a few simulated seconds.
FAST = dict(samples=64, image_size=48, time_limit=1.5, contact_points_per_segment=8)


@pytest.fixture(scope="module")
def airway():
    return make_airway(None)


# ------------------------------------------------------------------- configuration
@pytest.mark.parametrize("field,value,match", [
    ("dt", 0.0, "dt"),
    ("time_limit", -1.0, "time_limit"),
    ("camera_period", 0.01, "camera_period"),  # below dt
    ("max_selection_angle_deg", 200.0, "max_selection_angle_deg"),
    ("samples", 1, "samples"),
    ("clearance_extra", float("nan"), "clearance_extra"),
    ("reach_fraction", 0.0, "reach_fraction"),
    ("min_lead", -0.01, "min_lead"),
    ("heading_length", -0.01, "heading_length"),
    ("trail_centring", -0.01, "trail_centring"),
    ("plant", "rigid", "plant"),
    ("gravity", (0.0, float("nan"), 0.0), "gravity"),
    ("gravity", (0.0, 9.81), "gravity"),
    ("shape_feedback", "yes", "shape_feedback"),
])
def test_navigation_config_rejects_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        NavigationConfig(**{field: value})


def test_joystick_params_and_policy_validation():
    with pytest.raises(ValueError, match="bandwidth_hz"):
        JoystickParams(bandwidth_hz=0.0)
    with pytest.raises(ValueError, match="centred_deg"):
        JoystickParams(centred_deg=40.0, off_deg=30.0)
    with pytest.raises(ValueError, match="reaction_delay"):
        JoystickParams(reaction_delay=-0.1)
    with pytest.raises(ValueError, match="turn_angle_deg"):
        InsertionPolicy(turn_angle_deg=90.0)
    with pytest.raises(ValueError, match="min_fraction"):
        InsertionPolicy(min_fraction=1.5)
    with pytest.raises(ValueError, match="back_off_speed"):
        InsertionPolicy(back_off_speed=0.0)
    with pytest.raises(ValueError, match="stuck_time"):
        InsertionPolicy(stuck_time=float("nan"))


def test_insertion_policy_slows_near_the_wall_and_in_turns():
    pol = InsertionPolicy(v_max=0.01, slow_clearance=0.002, turn_angle_deg=60.0, min_fraction=0.4)
    assert pol.speed(0.01, 1.0) == pytest.approx(0.01)
    assert pol.speed(0.001, 1.0) == pytest.approx(0.005)  # half the slow-down clearance
    assert pol.speed(-0.01, 1.0) == pytest.approx(0.004)  # never below min_fraction
    assert pol.speed(0.01, math.cos(math.radians(80))) == pytest.approx(0.004)
    c = np.linspace(-0.005, 0.01, 50)
    v = [pol.speed(ci, 0.9) for ci in c]
    assert np.all(np.diff(v) >= -1e-15) and max(v) <= 0.01


# ------------------------------------------------------------------- route knowledge
@pytest.mark.parametrize("target,side", [("RB1", -1), ("RB10", -1), ("LB6", +1), ("LB1+2", +1)])
def test_route_guide_names_the_correct_main_bronchus_from_the_trachea(airway, target, side):
    """From anywhere in the trachea the desired direction leans toward the target's side
    (patient's right = -x, left = +x), even where the straight route line is still vertical."""
    g = RouteGuide(airway, target, final=0.06)
    for z in (0.15, 0.25, 0.29):
        for x in (-0.02, 0.0, 0.02):
            d = g.desired(np.array([x, 0.0, z]))
            assert d[0] * side > 0.1
            assert np.linalg.norm(d) == pytest.approx(1.0)
    assert g.index == 0  # still in the trachea


def test_route_guide_locates_monotonically_along_the_route(airway):
    g = RouteGuide(airway, "LB10", final=0.06)
    line = airway.route_centerline("LB10")
    idx = [g.locate(p) for p in line[::3]]
    assert idx[0] == 0 and idx[-1] == len(g.route) - 1
    assert np.all(np.diff(idx) >= 0)
    # near the target, the desired direction is the target itself
    p = airway.target("LB10").point - 0.03 * airway.branch("LB10").direction
    np.testing.assert_allclose(g.desired(p), airway.branch("LB10").direction, atol=1e-6)


# ------------------------------------------------------------------- joystick operator
class _Frame:
    def __init__(self, cam_R, inside=True):
        from cwbc.broncho.camera import CameraPose, PinholeCamera

        self.inside = inside
        self.pose = CameraPose(np.zeros(3), cam_R)
        self.camera = PinholeCamera(width=32, height=32)


def _obs(goal, dets=("d",), est=None):
    est = np.ones((32, 32)) if est is None else est
    return Observation(0.0, _Frame(np.eye(3)), est, list(dets), None, None if goal is None else np.asarray(goal, float),
                       np.array([0.0, 0.0, 1.0]))


def test_joystick_command_arrives_after_the_reaction_delay_through_the_low_pass():
    p = JoystickParams(reaction_delay=0.3, bandwidth_hz=1.0, motor_noise=0.0, motor_noise_floor=0.0,
                       perception_noise_px=0.0)
    dt = 0.05
    op = JoystickOperator(p, dt, np.random.default_rng(0))
    g = np.array([math.sin(0.2), 0.0, math.cos(0.2)])  # lumen 0.2 rad to the right
    op.perceive(_obs(g))
    out = [op.command()[0][0] for _ in range(60)]
    delay = int(round(0.3 / dt))
    assert all(o == 0.0 for o in out[:delay])
    assert out[delay] > 0
    # first-order response toward steer_gain * 0.2 with the time constant 1 / (2 pi f)
    target = p.steer_gain * 0.2
    alpha = 1 - math.exp(-2 * math.pi * 1.0 * dt)
    want = [target * (1 - (1 - alpha) ** (k + 1)) for k in range(60 - delay)]
    np.testing.assert_allclose(out[delay:], want, rtol=1e-12)


def test_joystick_insertion_slows_with_an_off_centre_lumen_and_retracts_on_red_out():
    p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0)
    op = JoystickOperator(p, 0.05, np.random.default_rng(0))
    op.perceive(_obs([0.0, 0.0, 1.0]))
    assert op.command()[1] == pytest.approx(p.v_max)
    a = math.radians(60)
    op.perceive(_obs([math.sin(a), 0.0, math.cos(a)]))
    assert op.command()[1] == pytest.approx(p.slow_fraction * p.v_max)
    op.perceive(_obs(None, dets=()))  # no opening in view: red-out
    speeds = [op.command()[1] for _ in range(int(p.retract_time / 0.05) + 2)]
    assert speeds[0] == -p.retract_speed and speeds[-1] >= 0


def test_joystick_pulls_back_farther_after_repeated_sticking():
    p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0, stuck_time=0.5, retract_time=0.5)
    dt = 0.05
    op = JoystickOperator(p, dt, np.random.default_rng(0))
    op.perceive(_obs([0.0, 0.0, 1.0]))

    def stuck_then_count():
        for _ in range(int(0.5 / dt) + 1):
            op.command()
            op.feedback(p.v_max * dt, 0.0)
        n = 0
        while op.command()[1] < 0:
            n += 1
        return n

    first, second = stuck_then_count(), stuck_then_count()
    assert second > first > 0


# ------------------------------------------------------------------- wall and kinematics
def test_wall_rule_never_lets_the_body_deeper_than_allowed(airway, rng):
    spec = RobotSpec.default()
    st = InsertionStage(spec)
    mon = ContactMonitor(airway, spec.plant.rod_radius)
    q = spec.zero()
    for _ in range(40):
        c_now = float(mon.clearance(st.backbone_world(q, 8)).min())
        q_cmd = spec.clip(q + rng.normal(scale=0.004, size=spec.nq))
        q, moved = _wall_blocks(st, mon, spec, q, q_cmd, 0.01, c_now, 0.001, 8)
        c = float(mon.clearance(st.backbone_world(q, 8)).min())
        assert c >= min(-0.001, c_now) - 1e-12
        assert 0.0 <= moved <= 0.01 + 1e-12


def _roadmap_clearance(stage, wall, spec, q, advance, pps=10):
    P, R = stage.predict([advance])
    X = P[0] + backbone(spec, q, pps) @ R[0].T
    return float(np.min(wall(X))) - spec.plant.rod_radius


@pytest.mark.parametrize("repair", [None, 5e-4])
def test_shield_never_brings_the_body_closer_to_the_roadmap_wall_than_allowed(airway, rng, repair):
    spec = RobotSpec.default()
    wall = airway.sdf_grid(airway.path_to("RB1"))
    st = InsertionStage(spec)
    q, dt, margin = spec.zero(), 0.05, 5e-4
    scaled = 0
    for _ in range(60):
        q_cmd = spec.clip(q + rng.normal(scale=0.003, size=spec.nq))
        v = float(rng.uniform(-0.01, 0.02))
        c_now = _roadmap_clearance(st, wall, spec, q, 0.0)
        q_s, v_s = _shield(st, wall, spec, q, q_cmd, v, dt, spec.plant.rod_radius, margin, 10, repair=repair)
        c_new = _roadmap_clearance(st, wall, spec, q_s, v_s * dt)
        assert c_new >= min(margin, c_now) - 1e-12
        # the step is a fraction of the command: the actuation on the segment q -> q_cmd, the
        # insertion v, v/2 or 0 -- or, with repair, a step of at most `repair` per entry that
        # gives a body within the margin more room, without insertion, or a full retreat
        a = np.linalg.lstsq((q_cmd - q)[:, None], q_s - q, rcond=None)[0][0] if np.any(q_cmd != q) else 0.0
        if np.allclose(q_s, q + a * (q_cmd - q), atol=1e-15) and 0.0 <= a <= 1.0 + 1e-12:
            assert any(abs(v_s - f * v) < 1e-15 for f in (1.0, 0.5, 0.0))
        else:
            assert repair is not None
            assert np.abs(q_s - q).max() <= max(repair, np.abs(q_cmd - q).max()) + 1e-15
            if v_s == 0.0:
                assert c_now < margin and c_new > c_now
            else:
                assert v < 0 and v_s == v  # a retreat reshaped to keep the margin
        scaled += not (np.array_equal(q_s, q_cmd) and v_s == v)
        q = q_s
        st.advance(v_s * dt)
        st.record_tip(st.backbone_world(q, 1)[-1])
    assert scaled > 0  # the random walk did meet the wall, so the filter was exercised


def _at_the_wall(st, wall, spec, target_clearance):
    """A bend of every segment the same way (into the trachea's wall), scaled by bisection until
    the body is ``target_clearance`` from the roadmap's wall."""
    hard = spec.zero()
    hard[1::3] = spec.q_max[1::3]
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _roadmap_clearance(st, wall, spec, mid * hard, 0.0) > target_clearance else (lo, mid)
    return lo * hard, hard


def test_shield_repair_frees_a_body_the_filter_would_freeze(airway):
    spec = RobotSpec.default()
    wall = airway.sdf_grid(airway.path_to("RB1"))
    st = InsertionStage(spec)
    r = spec.plant.rod_radius
    q, hard = _at_the_wall(st, wall, spec, 2e-4)  # inside the 0.5 mm margin
    c_now = _roadmap_clearance(st, wall, spec, q, 0.0)
    assert 1e-4 < c_now < 5e-4
    # a command further into the wall: without repair the filter can only stand still
    q_s, v_s = _shield(st, wall, spec, q, hard, 0.01, 0.05, r, 5e-4, 10)
    np.testing.assert_array_equal(q_s, q)
    assert v_s == 0.0
    # with repair it steps the actuation away from the wall, by at most the repair step
    q_s, v_s = _shield(st, wall, spec, q, hard, 0.01, 0.05, r, 5e-4, 10, repair=5e-4)
    assert v_s == 0.0
    assert 0 < np.abs(q_s - q).max() <= 5e-4 + 1e-15
    assert _roadmap_clearance(st, wall, spec, q_s, 0.0) > c_now
    # the bend that pushed it there is (partly) undone: the gradient points against it
    assert np.all((q_s - q)[1::3] <= 1e-15) and np.any((q_s - q)[1::3] < 0)
    # and a body with room is not "repaired": the command passes unchanged
    q_far, _ = _at_the_wall(st, wall, spec, 5e-3)
    small = q_far.copy()
    small[1] -= 1e-4
    q_s, v_s = _shield(st, wall, spec, q_far, small, 0.01, 0.05, r, 5e-4, 10, repair=5e-4)
    np.testing.assert_array_equal(q_s, small)


def test_shield_lets_a_wedged_body_back_off_by_reshaping_it(airway):
    """A wall that closes in behind the body: every plain retreat comes closer, so without repair
    the filter can only stand still; with repair it retreats at full speed, the actuation reshaped
    (by at most the repair step) so that the body keeps the margin."""
    spec = RobotSpec.default()
    st = InsertionStage(spec)
    for _ in range(40):  # 40 mm down a straight trail
        st.advance(0.001)
        st.record_tip(st.backbone_world(spec.zero(), 1)[-1] + 0.001 * st.direction)
    assert st.s_base > 0.02
    r, margin, dt, v, repair = spec.plant.rod_radius, 5e-4, 0.05, -0.01, 5e-4
    q = spec.zero()
    q[4], q[7] = 0.5 * spec.q_max[4], spec.q_max[7]  # the middle and distal segments bent
    X = st.backbone_world(q, 10)
    e = X[-1] - st.p
    e -= (e @ st.direction) * st.direction
    e /= np.linalg.norm(e)  # toward the bend
    k = 0.1  # the wall's tilt: 0.1 mm closer per mm of retreat

    def raw(P):
        return -(np.asarray(P) - st.p) @ e + k * ((np.asarray(P) - st.p) @ st.direction)

    a = r + margin - float(raw(X).min())

    def wall(P):
        return a + raw(P)

    assert int(np.argmin(wall(X))) == len(X) - 1  # the tip is where the wall is closest
    c_now = _roadmap_clearance(st, wall, spec, q, 0.0)
    assert c_now == pytest.approx(margin, abs=1e-12)
    assert _roadmap_clearance(st, wall, spec, q, v * dt) < margin - 4e-5  # a plain retreat: closer
    q_s, v_s = _shield(st, wall, spec, q, q, v, dt, r, margin, 10)
    np.testing.assert_array_equal(q_s, q)
    assert v_s == 0.0
    q_s, v_s = _shield(st, wall, spec, q, q, v, dt, r, margin, 10, repair=repair)
    assert v_s == v
    assert 0 < np.abs(q_s - q).max() <= repair + 1e-15
    assert _roadmap_clearance(st, wall, spec, q_s, v * dt) >= margin - 1e-12
    # forward the wall recedes: the command passes unchanged, repair or not
    q_f, v_f = _shield(st, wall, spec, q, q, 0.01, dt, r, margin, 10, repair=repair)
    np.testing.assert_array_equal(q_f, q)
    assert v_f == 0.01


def test_clearance_gradient_matches_the_change_of_the_smallest_clearance(airway, rng):
    spec = RobotSpec.default()
    wall = airway.sdf_grid(airway.path_to("RB1"))
    st = InsertionStage(spec)
    r = spec.plant.rod_radius
    q, _ = _at_the_wall(st, wall, spec, 1e-3)
    g = _clearance_gradient(st, wall, spec, q, r, 10)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    # a small step along +g gains room, along -g loses it, at the rate |g|^2 (to first order)
    h = 2e-5 / np.linalg.norm(g)
    up = _roadmap_clearance(st, wall, spec, q + h * g, 0.0)
    down = _roadmap_clearance(st, wall, spec, q - h * g, 0.0)
    c0 = _roadmap_clearance(st, wall, spec, q, 0.0)
    assert down < c0 < up
    assert (up - down) / (2 * h) == pytest.approx(float(g @ g), rel=0.3)


def test_follow_reference_slides_forward_into_the_path_and_back_onto_the_trail():
    """A body lying on a circular arc its tip drew, the planned path continuing the arc: the
    reference of a step that inserts by d is the body slid d along the arc, forward into the path
    or, backing off, back onto the trail behind the base; forward it is the plain "base, body,
    path" curve as before."""
    spec = RobotSpec.default()
    rho, s_base, L = 0.25, 0.1, 0.15
    arc = lambda s: np.stack([rho * (1 - np.cos(s / rho)), np.zeros_like(s), rho * np.sin(s / rho)], axis=-1)
    st = InsertionStage(spec, min_lead=0.0)
    st.trail = Trail(arc(np.linspace(0.0, s_base + L, 5001)))
    st.advance(s_base)
    s_i = np.linspace(0.0, L, 301)[1:]  # the body's points' arc lengths from the base
    x_b = st.to_base(arc(s_base + s_i))
    path = arc(s_base + L + np.linspace(0.0, 0.04, 81))
    s_ref = s_i * (L + 0.005) / L  # the reference asks for 5 mm more than the body has
    for v in (0.012, -0.01):
        steps = np.arange(1, 11) * 0.05 * v
        ref = _follow_reference(st, x_b, path, s_ref, steps)
        assert ref.shape == (10, len(s_i), 3)
        want = arc(s_base + s_ref[None, :] + steps[:, None])
        np.testing.assert_allclose(ref, want, atol=2e-6)  # polylines of 30-500 um chords
        if v > 0:
            plain = _curve_at(np.concatenate([st.p[None], st.to_world(x_b), path[1:]]), s_ref[None, :] + steps[:, None])
            np.testing.assert_array_equal(ref, plain)
    # backing off at the entrance there is no trail behind: the reference stays at the body
    st0 = InsertionStage(spec, min_lead=0.0)
    st0.trail = Trail(arc(np.linspace(0.0, L, 3001)))
    x0 = st0.to_base(arc(s_i))
    ref = _follow_reference(st0, x0, arc(L + np.linspace(0.0, 0.04, 81)), s_i, -0.005 * np.ones(3))
    np.testing.assert_allclose(ref, np.broadcast_to(arc(s_i), ref.shape), atol=2e-6)


def test_heading_reference_ends_at_the_tip_reference_pointing_along_the_goal():
    """A straight reference along z with the goal along x: the last ``length`` of it bends onto
    the line through the tip reference along x; the rest is unchanged; length 0 changes nothing."""
    m, L, length = 301, 0.15, 0.03
    s_ref = np.linspace(0.0, L, m)
    T = 3
    shape_w = np.zeros((T, m, 3))
    shape_w[:, :, 2] = s_ref + 0.002 * np.arange(T)[:, None]  # slid forward over the horizon
    tip_w = shape_w[:, -1, :] + np.array([0.001, 0.0, 0.0])  # a centred tip reference
    goal = np.array([1.0, 0.0, 0.0])
    out = _heading_reference(shape_w, tip_w, s_ref, goal, length)
    assert out.shape == shape_w.shape
    np.testing.assert_allclose(out[:, -1], tip_w, atol=1e-15)
    far = s_ref[-1] - s_ref >= length
    np.testing.assert_array_equal(out[:, far], shape_w[:, far])
    end = out[:, -1] - out[:, -2]
    end /= np.linalg.norm(end, axis=1, keepdims=True)
    assert np.all(np.degrees(np.arccos(end @ goal)) < 3.0)  # the reference ends pointing along the goal
    plain = shape_w[:, -1] - shape_w[:, -2]
    assert np.all(np.abs(plain @ goal) < 1e-12)  # (the plain one points along z)
    # in between, a point moves toward the goal line by its weight 1 - ds / length
    i = int(np.searchsorted(s_ref, L - 0.5 * length))
    ds = s_ref[-1] - s_ref[i]
    w = 1.0 - ds / length
    assert 0.4 < w < 0.6
    np.testing.assert_allclose(out[:, i], (1.0 - w) * shape_w[:, i] + w * (tip_w - ds * goal), atol=1e-15)
    np.testing.assert_array_equal(_heading_reference(shape_w, tip_w, s_ref, goal, 0.0), shape_w)


def test_centring_gives_a_point_near_the_wall_the_room_asked_for(airway):
    """A point 1 mm (body surface) from the trachea's wall is moved up the wall distance's
    gradient by the missing room: afterwards it has the room asked for (to the grid's accuracy);
    a point with more room than asked for is not moved."""
    wall = airway.sdf_grid(["trachea"])
    r = 0.0085
    tr = airway.branch("trachea")
    centre = tr.points[len(tr.points) // 2]
    R = float(tr.radius[len(tr.points) // 2])
    side = np.cross(tr.direction, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    p = centre + (R - r - 0.001) * side  # 1 mm of room
    assert float(wall(p)) - r == pytest.approx(0.001, abs=2e-4)
    off = _centring(wall, p, r, 0.003)
    assert float(off @ side) < 0  # toward the axis
    assert np.linalg.norm(off) == pytest.approx(0.003 - (float(wall(p)) - r), abs=1e-12)  # by the missing room
    assert float(wall(p + off)) - r == pytest.approx(0.003, abs=3e-4)
    np.testing.assert_array_equal(_centring(wall, centre, r, 0.003), np.zeros(3))
    np.testing.assert_array_equal(_centring(wall, p, r, 0.0), np.zeros(3))


def test_min_lead_is_the_shortest_body_by_default():
    spec = RobotSpec.default()
    assert _min_lead(spec, NavigationConfig()) == pytest.approx(spec.rest_length - 3 * 0.01)
    assert _min_lead(spec, NavigationConfig(extension_limit=None)) == pytest.approx(0.5 * spec.rest_length)
    assert _min_lead(spec, NavigationConfig(min_lead=0.05)) == 0.05


def test_shield_passes_a_safe_step_and_holds_back_one_into_the_wall(airway):
    spec = RobotSpec.default()
    wall = airway.sdf_grid(airway.path_to("RB1"))
    st = InsertionStage(spec)
    q = spec.zero()
    small = q.copy()
    small[1] = 1e-4
    q_s, v_s = _shield(st, wall, spec, q, small, 0.01, 0.05, spec.plant.rod_radius, 5e-4, 10)
    np.testing.assert_array_equal(q_s, small)
    assert v_s == 0.01
    hard = q.copy()
    hard[1::3] = spec.q_max[1::3]  # every segment bent fully the same way: into the trachea's wall
    assert _roadmap_clearance(st, wall, spec, hard, 0.0) < 0
    q_s, v_s = _shield(st, wall, spec, q, hard, 0.01, 0.05, spec.plant.rod_radius, 5e-4, 10)
    assert not np.array_equal(q_s, hard)
    assert _roadmap_clearance(st, wall, spec, q_s, v_s * 0.05) >= 5e-4


def test_extension_limit_narrows_only_the_extensions():
    spec = RobotSpec.default()
    assert with_extension_limit(spec, None) is spec
    nav = with_extension_limit(spec, 0.01)
    ext = np.arange(spec.nq) % 3 == 0
    np.testing.assert_array_equal(nav.q_max[ext], np.minimum(spec.q_max[ext], 0.01))
    np.testing.assert_array_equal(nav.q_min[ext], np.maximum(spec.q_min[ext], -0.01))
    np.testing.assert_array_equal(nav.q_max[~ext], spec.q_max[~ext])  # bending untouched
    np.testing.assert_array_equal(nav.q_min[~ext], spec.q_min[~ext])
    wide = with_extension_limit(spec, 1.0)  # never widens the robot's own bounds
    np.testing.assert_array_equal(wide.q_max, spec.q_max)
    with pytest.raises(ValueError, match="extension_limit"):
        NavigationConfig(extension_limit=0.0)


def test_task_settings_are_valid_and_trade_as_documented():
    for name, ts in TASK_SETTINGS.items():
        ModeSettings(**dict(ts.get("manager", {})))  # accepted by the task manager
        assert isinstance(ts["insertion"], InsertionPolicy), name
    bal, adv, clr = (TASK_SETTINGS[k]["insertion"] for k in ("balanced", "advance", "clearance"))
    assert adv.v_max > bal.v_max and adv.slow_clearance < bal.slow_clearance
    assert clr.slow_clearance > bal.slow_clearance and clr.v_max <= bal.v_max


def test_tangent_jacobian_predicts_small_tangent_changes(rng):
    spec = RobotSpec.default()
    for _ in range(5):
        q = random_q(spec, rng) * 0.5
        J = _tangent_jacobian(spec, q)
        dq = rng.normal(scale=1e-7, size=spec.nq)  # second-order terms ~2e-10
        _, R0 = backbone(spec, q, 1, frames=True)
        _, R1 = backbone(spec, q + dq, 1, frames=True)
        np.testing.assert_allclose(R1[-1][:, 2] - R0[-1][:, 2], J @ dq, atol=1e-9, rtol=0)


# ------------------------------------------------------------------- the plant in the airway
def test_nominal_airway_plant_is_the_kinematic_model_exactly(rng):
    spec = RobotSpec.default()
    st = InsertionStage(spec)
    st.advance(0.02)
    plant = AirwayPlant(spec, "nominal")
    assert plant.is_model
    for q in random_q(spec, rng, (3,)):
        X, R = plant.body_world(st, q, 10, frames=True)
        X0, R0 = st.backbone_world(q, 10, frames=True)
        np.testing.assert_array_equal(X, X0)
        np.testing.assert_array_equal(R, R0)
        np.testing.assert_array_equal(plant.backbone(q, 10, st.R), backbone(spec, q, 10))
    with pytest.raises(ValueError, match="plant"):
        AirwayPlant(spec, "rigid")
    with pytest.raises(ValueError, match="gravity"):
        AirwayPlant(spec, "cosserat", gravity=(0.0, 1.0))


def test_cosserat_airway_plant_sags_toward_the_patients_back_whichever_way_the_base_points():
    """Gravity is given in the phantom's frame (supine: -y posterior): a straight rod sags toward
    -y with the base along +z and still toward -y with the base turned; without gravity the
    straight rod is the model's straight line."""
    spec = RobotSpec.default()
    q = spec.zero()
    st = InsertionStage(spec)
    still = AirwayPlant(spec, "cosserat", gravity=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(still.body_world(st, q, 10), st.backbone_world(q, 10), atol=1e-9)
    plant = AirwayPlant(spec, "cosserat", gravity=(0.0, -9.81, 0.0))
    for tangent in [(0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 0.3, 1.0)]:
        st = InsertionStage(spec, direction=tangent)
        X = plant.body_world(st, q, 10)
        straight = st.backbone_world(q, 10)
        sag = X[-1] - straight[-1]
        t = np.asarray(tangent) / np.linalg.norm(tangent)
        g_perp = np.array([0.0, -1.0, 0.0]) - t * (-t[1])  # gravity's part across the rod
        assert np.linalg.norm(sag) > 1e-3  # a soft 150 mm rod sags by millimetres
        cos = float(sag @ g_perp) / (np.linalg.norm(sag) * np.linalg.norm(g_perp))
        assert cos > 0.99
        # the tip frame is turned onto the plant's tip tangent
        _, R = plant.body_world(st, q, 10, frames=True)
        fine = plant.body_world(st, q, 200)
        t_fine = fine[-1] - fine[-2]
        assert float(R[-1][:, 2] @ t_fine / np.linalg.norm(t_fine)) > math.cos(math.radians(1.0))
        np.testing.assert_allclose(R[-1].T @ R[-1], np.eye(3), atol=1e-12)


def test_shape_corrected_model_matches_the_measured_body_and_keeps_the_model_jacobian(rng):
    spec = RobotSpec.default()
    plant = AirwayPlant(spec, "cosserat")
    R = np.eye(3)
    q = random_q(spec, rng) * 0.3
    meas = plant.backbone(q, 10, R)
    model = ShapeCorrectedModel(spec)
    np.testing.assert_array_equal(model.backbone(q, 10), backbone(spec, q, 10))  # nothing measured yet
    model.measure(q, meas, 10)
    np.testing.assert_allclose(model.backbone(q, 10), meas, atol=1e-15)
    assert np.abs(meas - backbone(spec, q, 10)).max() > 2e-4  # the plant differs from the model
    dq = 1e-4 * rng.standard_normal((4, spec.nq))
    np.testing.assert_allclose(model.backbone(q + dq, 10) - model.backbone(q, 10),
                               backbone(spec, q + dq, 10) - backbone(spec, q, 10), atol=1e-15)
    # within a control step (0.2 mm of cable) of a measured shape the corrected model is far closer
    # to the plant than the model alone: the mismatch is nearly constant over a step
    err_corr, err_model = [], []
    for q0 in random_q(spec, rng, (4,)) * 0.3:
        m = ShapeCorrectedModel(spec)
        m.measure(q0, plant.backbone(q0, 10, R), 10)
        q2 = spec.clip(q0 + 2e-4 * rng.standard_normal(spec.nq))
        truth = plant.backbone(q2, 10, R)
        err_corr.append(np.abs(m.backbone(q2, 10) - truth).max())
        err_model.append(np.abs(backbone(spec, q2, 10) - truth).max())
    assert sum(err_corr) < 0.2 * sum(err_model)
    with pytest.raises(ValueError, match=r"\(30, 3\)"):
        model.measure(q, meas[:-1], 10)
    bad = meas.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        model.measure(q, bad, 10)


def test_shape_corrected_model_wraps_a_learned_model_of_the_same_robot(rng):
    spec = with_extension_limit(RobotSpec.default(), 0.01)

    class Scaled:  # a stand-in "learned" model: the kinematic model bent 10 % less
        def __init__(self, spec):
            self.spec = spec

        def backbone(self, q, pps):
            q = np.array(q, dtype=float)
            q[..., 1::3] *= 0.9
            q[..., 2::3] *= 0.9
            return backbone(self.spec, q, pps)

    base = Scaled(RobotSpec.default())  # other limits, same geometry: accepted
    m = ShapeCorrectedModel(spec, base)
    q = random_q(spec, rng) * 0.5
    np.testing.assert_array_equal(m.backbone(q, 10), base.backbone(q, 10))
    meas = backbone(spec, q, 10)
    m.measure(q, meas, 10)
    np.testing.assert_allclose(m.backbone(q, 10), meas, atol=1e-15)
    q2 = q + 1e-4
    np.testing.assert_allclose(m.backbone(q2, 10) - m.backbone(q, 10), base.backbone(q2, 10) - base.backbone(q, 10),
                               atol=1e-15)
    other = Scaled(make_spec([0.04, 0.05, 0.06]))
    with pytest.raises(ValueError, match="another robot"):
        ShapeCorrectedModel(spec, other)
    with pytest.raises(ValueError, match="backbone"):
        ShapeCorrectedModel(spec, object())


def test_shield_judges_the_step_with_the_body_model_it_is_given(airway):
    """The filter checks steps with the controller's body model: a body that the corrected model
    puts inside the margin is held back where the plain model would let it go."""
    spec = RobotSpec.default()
    wall = airway.sdf_grid(airway.path_to("RB1"))
    st = InsertionStage(spec)
    r = spec.plant.rod_radius
    q, hard = _at_the_wall(st, wall, spec, 3e-3)  # 3 mm of room by the model
    step = q + 0.002 * (hard - q)  # a little further into the wall: 0.8 mm closer by the model
    assert 1.5e-3 < _roadmap_clearance(st, wall, spec, step, 0.0) < 2.5e-3
    q_s, _ = _shield(st, wall, spec, q, step, 0.0, 0.05, r, 5e-4, 10)
    np.testing.assert_array_equal(q_s, step)  # the model says there is room
    shifted = ShapeCorrectedModel(spec)
    x = backbone(spec, q, 10)
    # a measured body 2.8 mm nearer the wall (against the wall distance's gradient at the tip)
    tip = st.to_world(x[-1])
    g = np.array([float(wall(tip + h)) for h in 1e-4 * np.eye(3)]) - float(wall(tip))
    shifted.measure(q, x - 2.8e-3 * (st.R.T @ (g / np.linalg.norm(g))), 10)
    q_s, _ = _shield(st, wall, spec, q, step, 0.0, 0.05, r, 5e-4, 10, body=shifted)
    assert not np.array_equal(q_s, step)


# ------------------------------------------------------------------- trials and files
def test_targets_are_resolved_and_checked(airway):
    assert len(resolve_targets(airway, "all")) == 18
    assert resolve_targets(airway, "RB1, LB6") == ["RB1", "LB6"]
    with pytest.raises(ValueError, match="unknown targets"):
        resolve_targets(airway, "RB11")


@pytest.mark.parametrize("mode", ["assisted", "joystick"])
def test_short_trial_records_and_logs_are_consistent(airway, mode):
    spec = RobotSpec.default()
    cfg = NavigationConfig(**FAST)
    r = navigate_target(airway, spec, "RB1", mode, config=cfg, seed=3)
    rec, log = r.record, r.log
    assert set(rec) >= {"name", "reached", "wall_contacts", "time_s", "path_length_m", "min_clearance_m"}
    N = len(log["t"])
    assert N == int(round(cfg.time_limit / cfg.dt)) + 1 and not rec["reached"]
    assert log["q"].shape == (N, spec.nq) and log["base"].shape == (N, 4, 4)
    assert log["backbone"].shape == (N, spec.n_segments * cfg.contact_points_per_segment, 3)
    assert np.all(spec.within_limits(log["q"]))
    # the insertion made is at most the insertion asked for, in the same direction
    assert log["speed"].shape == log["speed_request"].shape == (N,)
    assert np.all(np.abs(log["speed"]) <= np.abs(log["speed_request"]) + 1e-12)
    assert np.all(log["speed"] * log["speed_request"] >= 0.0)
    assert np.any(log["speed_request"] != 0.0)
    # the recorded metrics are the ones of the recorded body, against the whole tree
    clear = airway.signed_distance(log["backbone"]) - spec.plant.rod_radius
    np.testing.assert_allclose(log["clearance"], clear.min(axis=1), atol=1e-12)
    assert rec["min_clearance_m"] == pytest.approx(float(clear.min()), abs=1e-12)
    tip = log["backbone"][:, -1]
    assert rec["path_length_m"] == pytest.approx(float(np.linalg.norm(np.diff(tip, axis=0), axis=1).sum()), rel=1e-9)
    # the base moves along the trail: rotations stay orthonormal, the base only advances in the trachea here
    R = log["base"][:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # the same seed reproduces the trial exactly
    r2 = navigate_target(airway, spec, "RB1", mode, config=cfg, seed=3)
    np.testing.assert_array_equal(r2.log["q"], log["q"])


def test_run_navigation_writes_the_result_files(airway, tmp_path):
    spec = RobotSpec.default()
    out = tmp_path / "study" / "joystick"
    s = run_navigation(airway, spec, out, mode="joystick", targets="RB1,LB6", seed=1,
                       config=NavigationConfig(**FAST), progress=False, gif=False)
    data = json.loads((out / "summary.json").read_text())
    assert data == json.loads(json.dumps(s))
    assert [t["name"] for t in data["targets"]] == ["RB1", "LB6"]
    for t in data["targets"]:
        for k in ("name", "reached", "wall_contacts", "time_s", "path_length_m", "min_clearance_m"):
            assert k in t
        with np.load(out / f"{t['name']}.npz") as z:
            assert {"t", "q", "base", "backbone", "body_radius"} <= set(z.files)
            assert float(z["body_radius"]) == spec.plant.rod_radius
    assert (out / "phantom.json").exists() and (out / "paths.png").stat().st_size > 0
    assert (out / "camera_frames.png").exists()
    assert not list(out.glob("*.tmp*"))
    assert data["totals"]["n_targets"] == 2
    # the study table is rebuilt from the run folders it finds
    study = study_from_dirs(tmp_path / "study")
    assert [r["label"] for r in study["runs"]] == ["joystick"]
    assert (tmp_path / "study" / "study.md").read_text() == study["table"]
    (out / "summary.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        study_from_dirs(tmp_path / "study")
    with pytest.raises(ValueError, match="joystick"):
        run_navigation(airway, spec, None, mode="joystick", task="clearance", targets="RB1", progress=False)


def test_run_figures_name_the_set_up(airway, tmp_path, monkeypatch):
    """paths.png and camera_frames.png of a run off the default set-up name it in their titles
    (a randomized phantom's seed here), like study.md and modes.png."""
    import cwbc.broncho.figures as figs

    titles = {}
    monkeypatch.setattr(figs, "plot_navigation_paths", lambda a, r, path, title="": titles.setdefault("paths", title))
    monkeypatch.setattr(figs, "plot_camera_frames", lambda f, path, title="": titles.setdefault("frames", title))
    cfg = NavigationConfig(**{**FAST, "time_limit": 0.2})
    run_navigation(airway, RobotSpec.default(), tmp_path / "a", targets="RB1", config=cfg, progress=False, gif=False,
                   phantom_info={"seed": 3, "scale": airway.scale})
    assert titles["paths"] == "assisted/balanced (phantom seed 3): tip paths"
    assert titles["frames"] == "assisted/balanced (phantom seed 3), RB1: camera frames"
    titles.clear()
    run_navigation(airway, RobotSpec.default(), tmp_path / "b", targets="RB1", config=cfg, progress=False, gif=False)
    assert titles["paths"] == "assisted/balanced: tip paths"


def test_summary_and_table():
    recs = [
        {"name": "a", "reached": True, "wall_contacts": 1, "time_s": 50.0, "path_length_m": 0.5, "min_clearance_m": -0.001},
        {"name": "b", "reached": False, "wall_contacts": 3, "time_s": 120.0, "path_length_m": 0.4, "min_clearance_m": 0.002},
    ]
    t = summarize(recs)
    assert t["reached"] == 1 and t["wall_contacts_mean"] == 2.0
    assert t["wall_contacts_std"] == pytest.approx(math.sqrt(2.0))
    assert t["time_s_mean_reached"] == 50.0 and t["min_clearance_m"] == -0.001
    rows = [{"label": "joystick", "mode": "joystick", "task": None, "totals": t},
            {"label": "assisted-balanced", "mode": "assisted", "task": "balanced", "totals": t}]
    table = study_table(rows)
    assert "| joystick | 2.0 +- 1.4 | 1/2 |" in table and "7.4 +- 2.0" in table
    # a run off the default set-up says so after its label
    assert _setup("assisted", NavigationConfig().to_dict()) == "" and _setup("joystick", None) == ""
    off = NavigationConfig(plant="cosserat", shape_feedback=False, shield_margin=None).to_dict()
    assert _setup("assisted", off) == "cosserat plant, no shape feedback, no safety filter"
    assert _setup("joystick", off) == "cosserat plant"
    assert _setup("assisted", None, None, {"seed": None, "nominal": True}) == ""  # the nominal tree
    assert _setup("joystick", off, None, {"seed": 3, "nominal": False}) == "phantom seed 3, cosserat plant"
    assert _setup("assisted", None, None, {"file": "/data/patient7/phantom.json"}) == "phantom from phantom.json"
    rows[1]["setup"] = _setup("assisted", NavigationConfig(plant="cosserat").to_dict())
    assert "| assisted-balanced (cosserat plant) | 2.0 +- 1.4 |" in study_table(rows)


def test_paired_comparison_uses_only_targets_both_modes_reached():
    def rec(name, reached, t, c):
        return {"name": name, "reached": reached, "wall_contacts": 0, "time_s": t, "path_length_m": 0.1, "min_clearance_m": c}

    fast = [rec("a", True, 20.0, 0.001), rec("b", True, 30.0, 0.001), rec("c", False, 100.0, 0.0)]
    slow = [rec("a", True, 40.0, 0.002), rec("b", True, 60.0, 0.002), rec("c", True, 90.0, 0.002)]
    p = paired(fast, slow)
    assert p["both_reached"] == 2 and p["n_common"] == 3
    assert p["time_change"] == pytest.approx(50.0 / 100.0 - 1.0)  # c is left out: only slow reached it
    assert p["mean_min_clearance_m"] == pytest.approx((2.0 / 3.0 * 1e-3, 2e-3))
    assert paired(fast, [rec("z", True, 1.0, 0.0)])["time_change"] is None
    t = summarize(slow)
    rows = [{"label": "assisted-balanced", "mode": "assisted", "task": "balanced", "totals": t, "targets": slow},
            {"label": "assisted-advance", "mode": "assisted", "task": "advance", "totals": summarize(fast), "targets": fast}]
    assert "advance vs balanced, target by target: time -50 % on the 2 targets both reached" in study_table(rows)


def test_cli_help_states_the_configs_defaults():
    from cwbc_cli.main import cli

    out = CliRunner().invoke(cli, ["broncho", "navigate", "--help"]).output
    cfg = NavigationConfig()
    assert f"(default {cfg.samples})" in out and f"(default {cfg.time_limit:g})" in out


def test_cli_navigate_rejects_bad_targets_and_joystick_tasks(tmp_path):
    from cwbc_cli.main import cli

    runner = CliRunner()
    res = runner.invoke(cli, ["broncho", "navigate", "--targets", "XX9", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "unknown targets" in res.output
    res = runner.invoke(cli, ["broncho", "navigate", "--mode", "joystick", "--task", "advance", "--out", str(tmp_path / "y")])
    assert res.exit_code != 0 and "joystick" in res.output
    res = runner.invoke(cli, ["broncho", "navigate", "--help"])
    assert res.exit_code == 0 and "--task" in res.output and "summary.json" in res.output


def test_cli_navigate_passes_the_plant_and_the_ablations_to_the_trial(tmp_path):
    from cwbc_cli.main import cli

    out = tmp_path / "cos"
    res = CliRunner().invoke(cli, ["broncho", "navigate", "--targets", "RB1", "--time-limit", "0.3", "--samples", "8",
                                   "--plant", "cosserat", "--no-shape-feedback", "--no-safety-filter", "--no-gif",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "reached 0/1" in res.output and "time - (none reached)" in res.output and "nan" not in res.output
    cfg = json.loads((out / "summary.json").read_text())["config"]
    assert cfg["plant"] == "cosserat" and cfg["shape_feedback"] is False and cfg["shield_margin"] is None
    assert cfg["gravity"] == [0.0, -9.81, 0.0]
    res = CliRunner().invoke(cli, ["broncho", "navigate", "--plant", "rigid", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "nominal" in res.output and "cosserat" in res.output


def test_cli_navigate_plans_with_a_learned_model_and_says_so(tmp_path):
    """An untrained hybrid model (zero residual: the kinematic ODE in torch) drives a short trial;
    the summary names it; a model of another robot is refused with the geometry named."""
    from cwbc.learn import HybridModel
    from cwbc_cli.main import cli

    HybridModel(RobotSpec.default()).save(tmp_path / "m" / "model.pt")
    out = tmp_path / "run"
    args = ["broncho", "navigate", "--targets", "RB1", "--time-limit", "0.3", "--samples", "8", "--no-gif"]
    res = CliRunner().invoke(cli, args + ["--model", str(tmp_path / "m"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["controller_model"] == f"learned: {tmp_path / 'm'}"
    assert _setup("assisted", s["config"], s["controller_model"]) == "learned model"
    HybridModel(make_spec([0.04, 0.05, 0.06])).save(tmp_path / "other" / "model.pt")
    res = CliRunner().invoke(cli, args + ["--model", str(tmp_path / "other"), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "another robot" in res.output
    assert not (tmp_path / "x" / "summary.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("target", ["RB1", "RB4", "LB4"])
def test_assisted_navigation_reaches_a_segmental_target_without_wall_contact(airway, target):
    """The whole pipeline (camera, monocular depth, lumen detection, planned path, whole-body MPPI
    with the route's wall, insertion stage) reaches the target with the body clear of the wall;
    the metrics are the plant's own body against the whole tree."""
    r = navigate_target(airway, RobotSpec.default(), target, "assisted", config=NavigationConfig(), seed=0)
    assert r.record["reached"]
    assert r.record["wall_contacts"] == 0
    tip = r.log["backbone"][-1, -1]
    assert np.linalg.norm(tip - airway.target(target).point) <= 0.5 * airway.branch(target).radius[-1]


@pytest.mark.slow
def test_assisted_navigation_with_the_cosserat_plant_reaches_a_target_without_wall_contact(airway):
    """The plant differs from the controller's model (gravity sag, tendon coupling: millimetres at
    the tip); with the measured shape's offset the assisted mode still reaches RB1 without contact.
    The log's backbone is the Cosserat rod's, not the model's."""
    spec = RobotSpec.default()
    r = navigate_target(airway, spec, "RB1", "assisted", config=NavigationConfig(plant="cosserat"), seed=0)
    assert r.record["reached"] and r.record["wall_contacts"] == 0
    q, X = r.log["q"][-1], r.log["backbone"][-1]
    base = r.log["base"][-1]
    model = base[:3, 3] + backbone(with_extension_limit(spec, 0.01), q, 10) @ base[:3, :3].T
    assert np.abs(X - model).max() > 1e-3


def test_route_fit_example_runs_and_reports_the_lingula_as_marginal():
    """examples/broncho_route_fit.py backs a README claim: the centreline fit reaches LB4 with a
    smallest clearance within a millimetre of zero (neither clearly free nor deep in the wall)."""
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "examples" / "broncho_route_fit.py"), "LB4"],
                         capture_output=True, text=True, check=True, timeout=300).stdout
    last = [ln for ln in out.splitlines() if "smallest clearance along the route" in ln]
    assert len(last) == 1
    worst_mm = float(last[0].split("route ")[1].split(" mm")[0])
    assert -1.0 < worst_mm < 1.0
    # every fitted body along the way was reported, tip positions increasing
    tips = [float(ln.split("tip at")[1].split("mm")[0]) for ln in out.splitlines() if ln.startswith("  tip at")]
    assert len(tips) > 40 and tips == sorted(tips)


def test_mismatch_example_predicts_a_logged_cosserat_trials_steps(airway, tmp_path):
    """examples/broncho_mismatch.py backs a README claim (one step of the rod's tip motion is
    predicted well by the model's Jacobian); its ``predict`` part on a short logged trial."""
    import pathlib
    import subprocess
    import sys

    r = navigate_target(airway, RobotSpec.default(), "RB1", "assisted", config=NavigationConfig(**FAST, plant="cosserat"),
                        seed=0)
    np.savez(tmp_path / "RB1.npz", **r.log)
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "examples" / "broncho_mismatch.py"), "predict",
                          str(tmp_path / "RB1.npz")], capture_output=True, text=True, check=True, timeout=300).stdout
    line = [ln for ln in out.splitlines() if "kinematic Jacobian" in ln]
    assert len(line) == 1 and "learned" not in out
    moved = float(out.split("tip moved ")[1].split(" mm")[0])
    err = float(line[0].split("error ")[1].split(" mm")[0])
    assert moved > 0 and 0 <= err < 0.5 * moved


def test_contacts_example_names_the_body_part_and_branch_of_each_contact(airway, tmp_path):
    """examples/broncho_contacts.py backs the README's reading of the joystick baseline: a made-up
    log on the trachea's axis with the tip pushed into the wall at one step and a distal-segment
    point at another is counted as one tip and one segment-3 contact, both in the trachea."""
    import pathlib
    import subprocess
    import sys

    from cwbc.broncho.airway import save_phantom

    save_phantom(airway, tmp_path / "phantom.json")
    tr = airway.branch("trachea")
    a, d = tr.points[0], tr.direction
    side = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    n, m = 12, 30
    X = np.repeat((a + np.outer(np.linspace(0.01, 0.1, m), d))[None], n, axis=0)
    out = 2.0 * float(tr.radius.max())
    X[3:5, -1] += out * side  # the tip in the wall at steps 3-4
    X[8, 25] += out * side  # a distal-segment point (segment 3 of 3) at step 8
    on = np.zeros(n, bool)
    on[[3, 4, 8]] = True
    clearance = np.where(np.arange(n) < 3, 5e-4, 2.5e-3)  # 3 of 12 steps within 1 mm, all within 3 mm
    np.savez(tmp_path / "RB1.npz", backbone=X, in_contact=on, body_radius=np.asarray(0.002), t=np.arange(n) * 0.1,
             clearance=clearance)
    (tmp_path / "summary.json").write_text(json.dumps({"targets": [{"name": "RB1", "reached": True}]}))
    root = pathlib.Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "examples" / "broncho_contacts.py"), str(tmp_path), "--near", "1,3"],
                         capture_output=True, text=True, check=True, timeout=120).stdout
    assert "over the 1 targets every run reached" in res and "1 mm 25.0 %, 3 mm 100.0 %" in res
    assert "2 contacts in 1 trials" in res
    assert "segment 3 1 (50 %)" in res and "tip 1 (50 %)" in res
    assert "tip in: trachea 2" in res and "RB1 trachea 0.3 s" in res


def test_joystick_variants_example_reports_each_variant():
    """examples/broncho_joystick_variants.py backs the README's line that a stronger or faster
    joystick operator does not reach more targets; a 2 s run prints one line per variant."""
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "examples" / "broncho_joystick_variants.py"), "--targets", "RB1",
                          "--time-limit", "2", "--jobs", "1"], capture_output=True, text=True, check=True, timeout=300).stdout
    lines = [ln for ln in out.splitlines() if ": reached " in ln]
    assert [ln.split(":")[0] for ln in lines] == ["default", "steer gain 2.0", "camera 0.1 s", "both", "insertion 8 mm/s"]
    assert all("reached 0/1 (none)" in ln for ln in lines)  # 2 s: still in the trachea


def test_broncho_examples_refuse_bad_arguments_with_a_message(tmp_path):
    """The two examples name the bad argument instead of a traceback."""
    import pathlib
    import subprocess
    import sys

    ex = pathlib.Path(__file__).resolve().parents[1] / "examples"
    cases = [(["broncho_contacts.py", str(tmp_path), "--near", "1,x"], "--near must be comma-separated"),
             (["broncho_contacts.py", str(tmp_path), "--near", "0"], "--near distances must be > 0"),
             (["broncho_contacts.py", str(tmp_path / "none")], "phantom.json"),
             (["broncho_joystick_variants.py", "--targets", "RB99"], "--targets: unknown RB99")]
    for args, msg in cases:
        r = subprocess.run([sys.executable, str(ex / args[0]), *args[1:]], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
