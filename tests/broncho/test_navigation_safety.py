"""The assisted mode's safety filter: never closer to the roadmap's wall than allowed, the repair
step that frees a frozen body, the reshaped retreat of a wedged one, the clearance gradient."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.insertion import InsertionStage
from cwbc.broncho.navigation import ShapeCorrectedModel
from cwbc.broncho.navigation.safety import _clearance_gradient, _shield
from cwbc.model import backbone
from cwbc.robot import RobotSpec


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
