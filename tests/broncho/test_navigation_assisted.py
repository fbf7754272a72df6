"""The assisted mode's insertion policy, task settings and follow-the-leader references."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cwbc
from cwbc.broncho.insertion import InsertionStage, Trail
from cwbc.broncho.navigation import TASK_SETTINGS, InsertionPolicy, with_extension_limit
from cwbc.broncho.navigation.assisted import (
    _centring,
    _curve_at,
    _follow_reference,
    _heading_reference,
    barrier_lift,
)
from cwbc.control import MPPI, CostWeights, ModeSettings, MPPIConfig, SDFObstacle
from cwbc.geometry import GridSDF
from cwbc.robot import RobotSpec


def test_insertion_policy_slows_near_the_wall_and_in_turns():
    pol = InsertionPolicy(v_max=0.01, slow_clearance=0.002, turn_angle_deg=60.0, min_fraction=0.4)
    assert pol.speed(0.01, 1.0) == pytest.approx(0.01)
    assert pol.speed(0.001, 1.0) == pytest.approx(0.005)  # half the slow-down clearance
    assert pol.speed(-0.01, 1.0) == pytest.approx(0.004)  # never below min_fraction
    assert pol.speed(0.01, math.cos(math.radians(80))) == pytest.approx(0.004)
    c = np.linspace(-0.005, 0.01, 50)
    v = [pol.speed(ci, 0.9) for ci in c]
    assert np.all(np.diff(v) >= -1e-15) and max(v) <= 0.01


def test_task_settings_are_valid_and_trade_as_documented():
    for name, ts in TASK_SETTINGS.items():
        ModeSettings(**dict(ts.get("manager", {})))  # accepted by the task manager
        assert isinstance(ts["insertion"], InsertionPolicy), name
    bal, adv, clr = (TASK_SETTINGS[k]["insertion"] for k in ("balanced", "advance", "clearance"))
    assert adv.v_max > bal.v_max and adv.slow_clearance < bal.slow_clearance
    assert clr.slow_clearance > bal.slow_clearance and clr.v_max <= bal.v_max


def test_follow_reference_slides_forward_into_the_path_and_back_onto_the_trail():
    """A body lying on a circular arc its tip drew, the planned path continuing the arc: the
    reference of a step that inserts by d is the body slid d along the arc, forward into the path
    or, backing off, back onto the trail behind the base; forward it is the plain "base, body,
    path" curve as before."""
    spec = RobotSpec.default()
    rho, s_base, L = 0.25, 0.1, 0.15

    def arc(s):
        return np.stack([rho * (1 - np.cos(s / rho)), np.zeros_like(s), rho * np.sin(s / rho)], axis=-1)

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


def test_barrier_lift_follows_the_room_between_the_filter_margin_and_the_barrier():
    """The barrier's clearance ``zone - lift`` is the barrier's own while the body has ``zone +
    slack`` or more, the room less the slack below that, never below the floor, and continuous in
    the room; the lift is never negative."""
    zone, floor, slack = 0.002, 0.0005, 0.0003
    rooms = np.linspace(-0.001, 0.004, 501)
    keep = np.array([zone - barrier_lift(r, zone, floor, slack) for r in rooms])
    assert np.all(keep <= zone + 1e-15) and np.all(keep >= floor - 1e-15)
    np.testing.assert_allclose(keep[rooms >= zone + slack], zone, atol=1e-15)
    mid = (rooms - slack > floor) & (rooms < zone + slack)
    np.testing.assert_allclose(keep[mid], rooms[mid] - slack, atol=1e-15)
    np.testing.assert_allclose(keep[rooms - slack <= floor], floor, atol=1e-15)
    assert np.abs(np.diff(keep)).max() <= np.diff(rooms).max() + 1e-15  # continuous (1-Lipschitz) in the room
    assert barrier_lift(0.001, zone, 0.003, slack) == 0.0  # a floor above the barrier's clearance: no lift


def _tapering_tube(spec, room_at_tip, taper):
    """A lumen around the straight body (q = 0, along z) that leaves its surface ``room_at_tip``
    at the tip and narrows by ``taper`` m of radius per m from 10 mm behind it on."""
    r = spec.plant.rod_radius
    z0 = float(cwbc.tip(spec, spec.zero())[2])

    def field(p):
        return r + room_at_tip - taper * np.clip(p[..., 2] - z0 + 0.01, 0.0, None) - np.hypot(p[..., 0], p[..., 1])

    return field, GridSDF.sample(field, [-0.03, -0.03, -0.02], [0.03, 0.03, 0.22], 0.0015, source_lipschitz=1.0)


@pytest.mark.parametrize("slack", [None, 3e-4])
def test_a_barrier_that_follows_the_body_lets_it_advance_in_a_narrow_lumen(slack):
    """Inside the MPPI barrier's clearance (1.5 mm of room, the barrier keeps 2 mm) every sample is
    barred, and the least violating one holds the body still: the tip does not move toward a
    reference 15 mm ahead, though the lumen narrows by only 0.3 mm over those 15 mm.  With the
    barrier following the body (its clearance the room less 0.3 mm, never below the 0.5 mm floor)
    the references rank the samples again: the tip reaches the reference, staying on the axis,
    and the body never comes closer than the floor (exact distances of a dense backbone)."""
    spec = with_extension_limit(RobotSpec.default(), 0.01)
    r = spec.plant.rod_radius
    field, grid = _tapering_tube(spec, 0.0015, 0.02)
    w = CostWeights(clearance=r + 0.001)
    zone = w.clearance + w.clearance_margin - r
    ctrl = MPPI(spec, MPPIConfig(samples=500, horizon=10, seed=0, iterations=1), w)
    q = spec.zero()
    tip0 = cwbc.tip(spec, q)
    ref = tip0 + np.array([0.0, 0.0, 0.015])
    closest = np.inf
    for _ in range(25):
        room = float(grid(cwbc.backbone(spec, q, 10)).min()) - r
        assert room < zone  # inside the barrier's clearance throughout
        wall = grid if slack is None else grid.raised(barrier_lift(room, zone, 0.0005, slack))
        q = spec.clip(ctrl.step(q, ref, obstacles=SDFObstacle(wall)))
        closest = min(closest, float(field(cwbc.backbone(spec, q, 50)).min()) - r)
    tip = cwbc.tip(spec, q)
    if slack is None:
        assert ctrl.info.cost_min >= w.w_obs  # every sample barred
        assert tip[2] - tip0[2] < 0.002
    else:
        assert ctrl.info.cost_min < w.w_obs
        assert tip[2] - tip0[2] > 0.012 and np.hypot(tip[0], tip[1]) < 0.001
        assert closest > 0.0005
