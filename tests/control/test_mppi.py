"""The MPPI controller: limits never exceeded, reproducible randomness, reaching, obstacle
clearance, run-time weights and bounds, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cwbc
from cwbc.control import MPPI, CostWeights, MPPIConfig, ObstacleSet, Sphere

from ..conftest import SPECS, random_q

SMALL = dict(samples=128, horizon=6)


def reach(spec, target, config, steps, weights=None, obstacles=None):
    ctrl = MPPI(spec, config, weights)
    q = spec.zero()
    errs, qs = [], []
    for _ in range(steps):
        q = ctrl.step(q, target, obstacles=obstacles)
        qs.append(q)
        errs.append(np.linalg.norm(cwbc.tip(spec, q) - target))
    return np.array(errs), np.array(qs), ctrl


# ------------------------------------------------------------------------ limits
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    scale=st.floats(0.0, 1.0),
    far=st.floats(0.0, 0.5),
    narrow=st.booleans(),
    knots=st.integers(1, 6),
    guide=st.sampled_from([0.0, 0.5, 1.0]),
    max_step=st.sampled_from([None, 1e-3, 1e-2]),
)
def test_commands_never_leave_the_bounds(seed, scale, far, narrow, knots, guide, max_step):
    spec = SPECS["default"]
    rng = np.random.default_rng(seed)
    cfg = MPPIConfig(seed=seed, noise_sigma=3e-3, noise_knots=knots, lq_guide=guide, max_step=max_step, **SMALL)
    ctrl = MPPI(spec, cfg)
    lo, hi = spec.q_min, spec.q_max
    if narrow:
        a, b = np.sort(rng.uniform(spec.q_min, spec.q_max, (2, spec.nq)), axis=0)
        ctrl.set_bounds(a, b)
        lo, hi = a, b
    q = np.clip(random_q(spec, rng) * scale, spec.q_min, spec.q_max)
    for _ in range(3):
        # a target anywhere, reachable or not: the clamp must hold regardless
        target = rng.normal(size=(cfg.horizon, 3)) * far + [0, 0, 0.1]
        q_new = ctrl.step(q, target)
        assert q_new.shape == (spec.nq,)
        assert np.all(q_new >= lo) and np.all(q_new <= hi)
        assert np.all(q_new >= spec.q_min) and np.all(q_new <= spec.q_max)
        if max_step is not None:
            inside = np.clip(q, lo, hi)  # the trust region is measured from the current q
            assert np.all(np.abs(q_new - inside) <= max_step + 1e-15) or not np.allclose(inside, q)
        q = q_new
    plan = ctrl.plan
    assert np.all(plan >= lo - 1e-15) and np.all(plan <= hi + 1e-15)


def test_frozen_entry_holds_its_value(spec):
    ctrl = MPPI(spec, MPPIConfig(seed=3, **SMALL))
    lo, hi = spec.q_min.copy(), spec.q_max.copy()
    lo[4] = hi[4] = 0.0  # freeze c1 of segment 2 at 0
    ctrl.set_bounds(lo, hi)
    q = spec.zero()
    for _ in range(5):
        q = ctrl.step(q, [0.03, 0.02, 0.12])
        assert q[4] == 0.0


# ----------------------------------------------------------------- reproducibility
def test_seeds_reproduce_exactly_and_differ(spec):
    target = np.array([0.03, -0.01, 0.13])

    def run(seed, reset_first=None):
        ctrl = reset_first or MPPI(spec, MPPIConfig(seed=seed, **SMALL))
        q = spec.zero()
        out = []
        for _ in range(4):
            q = ctrl.step(q, target)
            out.append(q)
        return np.array(out), ctrl

    a, ctrl = run(5)
    b, _ = run(5)
    np.testing.assert_array_equal(a, b)
    ctrl.reset()  # back to the seed and no plan: the same run again
    c, _ = run(None, reset_first=ctrl)
    np.testing.assert_array_equal(a, c)
    d, _ = run(6)
    assert not np.array_equal(a, d)


def test_no_global_random_state(spec):
    np.random.seed(0)
    before = np.random.get_state()[1].copy()
    ctrl = MPPI(spec, MPPIConfig(seed=1, **SMALL))
    ctrl.step(spec.zero(), [0.02, 0.0, 0.14])
    np.testing.assert_array_equal(np.random.get_state()[1], before)


# ------------------------------------------------------------------------ physics
@pytest.mark.parametrize("trial", range(4))
def test_reaches_a_feasible_static_target_sub_millimetre(spec, trial):
    rng = np.random.default_rng(100 + trial)
    target = cwbc.tip(spec, random_q(spec, rng))  # reachable by construction
    errs, _, ctrl = reach(spec, target, MPPIConfig(seed=trial), steps=40)
    assert errs[-1] < 1e-3, f"final tip error {errs[-1] * 1e3:.3f} mm"
    assert np.all(errs[-5:] < 1e-3)  # and it stays there
    info = ctrl.info
    assert 1.0 <= info.ess <= ctrl.config.samples
    assert 0.0 <= info.entropy <= np.log(ctrl.config.samples) + 1e-12
    assert info.t_step_s > info.t_jacobian_s > 0


def test_reaches_on_robots_of_other_sizes(any_spec):
    rng = np.random.default_rng(11)
    target = cwbc.tip(any_spec, random_q(any_spec, rng) * 0.7)
    errs, _, _ = reach(any_spec, target, MPPIConfig(seed=2, samples=400), steps=40)
    assert errs[-1] < 1e-3, f"{any_spec.name}: final tip error {errs[-1] * 1e3:.3f} mm"


def test_plain_mppi_without_guide_still_converges(spec):
    """lq_guide = 0 is the paper's algorithm (samples around the shifted plan only)."""
    rng = np.random.default_rng(5)
    target = cwbc.tip(spec, random_q(spec, rng) * 0.5)
    errs, _, _ = reach(spec, target, MPPIConfig(seed=1, lq_guide=0.0, noise_sigma=5e-4), steps=60)
    assert errs[-1] < 0.3 * errs[0] and errs[-1] < 2e-3


def test_nonlinear_rollout_reaches(spec):
    rng = np.random.default_rng(8)
    target = cwbc.tip(spec, random_q(spec, rng) * 0.6)
    errs, _, _ = reach(spec, target, MPPIConfig(seed=0, rollout="nonlinear", samples=200, horizon=5), steps=30)
    assert errs[-1] < 1e-3


def test_model_matches_the_library_jacobian(spec, rng):
    ctrl = MPPI(spec, MPPIConfig(**SMALL))
    q = random_q(spec, rng) * 0.8
    x0, J = ctrl._model(q)
    np.testing.assert_array_equal(J, cwbc.jacobian(spec, q, ctrl.pps, method="central"))
    np.testing.assert_array_equal(x0, cwbc.backbone(spec, q, ctrl.pps))


def test_obstacle_barrier_keeps_the_clearance(spec):
    """A sphere beside the unobstructed reaching path: without it in the cost the body passes
    within 1.5 cm; with it the (densely sampled) backbone never comes within the clearance,
    up to the first-order model's error (0.5 mm)."""
    target = np.array([0.04, 0.0, 0.13])
    sphere = Sphere([0.036, 0.01, 0.096], 0.01)
    obs = ObstacleSet.from_shapes([sphere])
    w = CostWeights()
    assert obs.min_distance(cwbc.backbone(spec, spec.zero(), 50)) > w.clearance  # starts clear

    def min_clearance(obstacles):
        _, qs, _ = reach(spec, target, MPPIConfig(seed=0), steps=30, obstacles=obstacles)
        return obs.min_distance(cwbc.backbone(spec, qs, 50)).min()

    assert min_clearance(None) < 0.015  # the test is meaningful: the free path cuts the clearance
    assert min_clearance([sphere]) > w.clearance - 5e-4


def test_moving_obstacles_over_the_horizon(spec):
    cfg = MPPIConfig(seed=0, **SMALL)
    ctrl = MPPI(spec, cfg)
    centers = np.array([[0.03, 0.0, 0.1]]) + np.linspace(0, 0.01, cfg.horizon)[:, None, None]
    obs = ObstacleSet.moving_spheres(centers, [0.01])
    q = ctrl.step(spec.zero(), [0.02, 0.0, 0.14], obstacles=obs)
    assert np.all(np.isfinite(q))
    bad = ObstacleSet.moving_spheres(np.zeros((cfg.horizon + 1, 1, 3)), [0.01])
    with pytest.raises(ValueError, match="batch shape"):
        ctrl.step(spec.zero(), [0.02, 0.0, 0.14], obstacles=bad)


# ----------------------------------------------------- run-time weights and bounds
def test_set_weights_changes_the_objective(spec):
    ctrl = MPPI(spec, MPPIConfig(seed=0, **SMALL))
    assert ctrl.set_weights(w_tip=300.0).w_tip == 300.0
    assert ctrl.weights.w_shape == 10.0
    ctrl.set_weights(CostWeights(w_shape=0.0))
    assert ctrl.weights == CostWeights(w_shape=0.0)
    with pytest.raises(ValueError, match="w_u must be >= 0"):
        ctrl.set_weights(w_u=-1.0)
    with pytest.raises(ValueError, match="unknown weight"):
        ctrl.set_weights(tip=1.0)
    # w_tip = 0: nothing pulls the tip, the robot stays (shape and smoothness terms)
    ctrl = MPPI(spec, MPPIConfig(seed=0, **SMALL), CostWeights(w_tip=0.0, w_term=0.0))
    q = ctrl.step(spec.zero(), [0.05, 0.0, 0.1])
    assert np.linalg.norm(cwbc.tip(spec, q) - cwbc.tip(spec, spec.zero())) < 1e-3


def test_set_bounds_validation(spec):
    ctrl = MPPI(spec, MPPIConfig(**SMALL))
    hi = spec.q_max.copy()
    hi[0] = 0.05  # beyond the hardware limit 0.03
    with pytest.raises(ValueError, match=r"q_max\[0\].*outside its limits"):
        ctrl.set_bounds(None, hi)
    lo = spec.q_min.copy()
    lo[2] = 0.01
    hi = spec.q_max.copy()
    hi[2] = 0.0
    with pytest.raises(ValueError, match=r"q_min\[2\].*above q_max\[2\]"):
        ctrl.set_bounds(lo, hi)
    with pytest.raises(ValueError, match="shape"):
        ctrl.set_bounds(np.zeros(3), None)
    ctrl.set_bounds(spec.q_min * 0.5, None)
    np.testing.assert_array_equal(ctrl.bounds[0], spec.q_min * 0.5)
    ctrl.set_bounds()
    np.testing.assert_array_equal(ctrl.bounds[1], spec.q_max)


# --------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "kw, match",
    [
        ({"samples": 1}, "samples must be an integer >= 2"),
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"temperature": 0.0}, "temperature must be a finite number > 0"),
        ({"noise_sigma": -1e-3}, "noise_sigma must be a finite number >= 0"),
        ({"noise_sigma": 0.0}, "at least one entry > 0"),
        ({"noise_knots": 11}, r"noise_knots must be in \[1, horizon = 10\]"),
        ({"rollout": "cubic"}, "rollout must be one of"),
        ({"lq_guide": 1.5}, r"lq_guide must be a finite number in \[0, 1\]"),
        ({"control_cost": 2.0}, r"control_cost must be a finite number in \[0, 1\]"),
        ({"max_step": 0.0}, "max_step must be a finite number > 0"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"dt": float("nan")}, "dt must be a finite number > 0"),
        ({"points_per_segment": 0}, "points_per_segment"),
    ],
)
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        MPPIConfig(**kw)


def test_config_roundtrip_and_sigma_expansion(spec):
    cfg = MPPIConfig(noise_sigma=(1e-3, 2e-4, 2e-4))
    assert MPPIConfig.from_dict(cfg.to_dict()) == cfg
    free = MPPIConfig(max_step=None)
    assert free.to_dict()["max_step"] == float("inf") and MPPIConfig.from_dict(free.to_dict()) == free
    np.testing.assert_array_equal(cfg.sigma_vector(spec), np.tile([1e-3, 2e-4, 2e-4], 3))
    with pytest.raises(ValueError, match="noise_sigma has 2 entries"):
        MPPI(spec, MPPIConfig(noise_sigma=(1e-3, 1e-3)))
    with pytest.raises(ValueError, match="unknown MPPI setting"):
        MPPIConfig.from_dict({"sample": 10})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.samples = 3  # type: ignore[misc]


def test_step_input_validation(spec):
    ctrl = MPPI(spec, MPPIConfig(**SMALL))
    T = ctrl.config.horizon
    ok = np.zeros((T, 3)) + [0, 0, 0.14]
    with pytest.raises(ValueError, match=r"tip_ref must have shape \(6, 3\)"):
        ctrl.step(spec.zero(), np.zeros((T + 1, 3)))
    with pytest.raises(ValueError, match="tip_ref contains NaN"):
        ctrl.step(spec.zero(), np.full((T, 3), np.nan))
    q = spec.zero()
    q[1] = 0.02
    with pytest.raises(ValueError, match=r"q\[1\] \(c1_1\) = 0.02 m is outside its limits \[-0.015, 0.015\]"):
        ctrl.step(q, ok)
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 9\)"):
        ctrl.step(np.zeros(8), ok)
    with pytest.raises(ValueError, match=r"q must have shape \(9,\)"):
        ctrl.step(np.zeros((2, 9)), ok)
    with pytest.raises(ValueError, match="q contains NaN"):
        ctrl.step(np.full(9, np.nan), ok)
    with pytest.raises(ValueError, match=r"shape_ref must have shape \(30, 3\)"):
        ctrl.step(spec.zero(), ok, shape_ref=np.zeros((29, 3)))
    with pytest.raises(ValueError, match="obstacles must be"):
        ctrl.step(spec.zero(), ok, obstacles="sphere")
    with pytest.raises(ValueError, match="spec must be a RobotSpec"):
        MPPI("default")


def test_control_cost_term_runs_inside_bounds(spec):
    cfg = MPPIConfig(seed=0, control_cost=1.0, **SMALL)
    errs, qs, _ = reach(spec, np.array([0.03, 0.01, 0.13]), cfg, steps=10)
    assert np.all(qs >= spec.q_min) and np.all(qs <= spec.q_max)
    assert errs[-1] < errs[0]


def test_shape_reference_is_followed(spec, rng):
    """With a full desired backbone (from a feasible configuration) and a strong shape weight,
    the whole body converges to it, not only the tip."""
    q_goal = random_q(spec, rng) * 0.5
    ctrl = MPPI(spec, MPPIConfig(seed=0))
    shape = cwbc.backbone(spec, q_goal, ctrl.pps)
    ctrl.set_weights(w_shape=1000.0)
    q = spec.zero()
    for _ in range(40):
        q = ctrl.step(q, shape[-1], shape_ref=shape)
    err = np.linalg.norm(cwbc.backbone(spec, q, ctrl.pps) - shape, axis=-1).mean()
    assert err < 1e-3, f"mean backbone error {err * 1e3:.3f} mm"


def test_guide_shortcut_equals_the_general_path(spec, rng):
    """The guide samples' costs are evaluated as a quadratic in their offset (no arrays); a
    far-away obstacle forces the general path (every sequence formed and evaluated) on the same
    random stream: the plans must agree to round-off."""
    far = Sphere([10.0, 0.0, 0.0], 0.01)
    a = MPPI(spec, MPPIConfig(seed=4))
    b = MPPI(spec, MPPIConfig(seed=4))
    qa = qb = random_q(spec, rng) * 0.3
    target = cwbc.tip(spec, random_q(spec, rng) * 0.3)
    for _ in range(5):
        qa = a.step(qa, target)
        qb = b.step(qb, target, obstacles=[far])
        np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.info.cost_min, b.info.cost_min, rtol=1e-9)


def test_directional_tip_metric_ignores_errors_across_the_direction(spec):
    """With M = d d^T only the error along d counts: a target displaced across d is no reason to
    move, a target displaced along d is reached along d."""
    d = np.array([1.0, 0.0, 0.0])
    w = CostWeights(tip_metric=np.outer(d, d).tolist())
    start = cwbc.tip(spec, spec.zero())
    errs, qs, _ = reach(spec, start + [0.0, 0.03, -0.01], MPPIConfig(seed=0), steps=20, weights=w)
    assert np.linalg.norm(cwbc.tip(spec, qs[-1]) - start) < 1e-3  # nothing to gain: stays
    target = start + [0.03, 0.03, -0.01]
    _, qs, _ = reach(spec, target, MPPIConfig(seed=0), steps=40, weights=w)
    tip = cwbc.tip(spec, qs[-1])
    assert abs((tip - target) @ d) < 1e-3  # along d: reached
    assert abs(tip[1] - start[1]) < 5e-3  # across d: no need to follow


def test_segment_shape_scale_must_match_the_robot(spec):
    with pytest.raises(ValueError, match="segment_shape_scale has 2 entries; the robot has 3"):
        MPPI(spec, MPPIConfig(**SMALL), CostWeights(segment_shape_scale=(1.0, 1.0)))
    ctrl = MPPI(spec, MPPIConfig(**SMALL))
    with pytest.raises(ValueError, match="segment_shape_scale has 4 entries"):
        ctrl.set_weights(segment_shape_scale=(1.0, 1.0, 1.0, 1.0))
    ctrl.set_weights(segment_shape_scale=(0.0, 1.0, 2.0))
    assert np.all(np.isfinite(ctrl.step(spec.zero(), [0.02, 0.0, 0.14])))


def test_sdf_obstacle_keeps_the_body_inside_a_lumen(spec):
    """An SDF obstacle that is everything outside a vertical tube of radius 0.035 m (a lumen):
    with a 0.02 m clearance the body must stay within 0.015 m of the axis, even when the target
    lies beyond that (the tip stops at the wall's clearance instead)."""
    from cwbc.control import SDFObstacle

    lumen = SDFObstacle(lambda p: 0.035 - np.hypot(p[..., 0], p[..., 1]), name="tube")
    target = np.array([0.03, 0.0, 0.13])
    errs, qs, _ = reach(spec, target, MPPIConfig(seed=0), steps=40, obstacles=lumen)
    radial = np.hypot(*cwbc.backbone(spec, qs, 50)[..., :2].transpose(2, 0, 1))
    assert radial.max() < 0.015 + 5e-4
    assert radial[-1].max() > 0.012  # it does go as far as it may
    # the same tube as a plain function of the free run: without it the body leaves the tube
    _, free, _ = reach(spec, target, MPPIConfig(seed=0), steps=40)
    assert np.hypot(*cwbc.backbone(spec, free, 50)[..., :2].transpose(2, 0, 1)).max() > 0.025


def test_trust_region_can_be_changed_at_run_time(spec):
    ctrl = MPPI(spec, MPPIConfig(**SMALL))
    assert ctrl.max_step == pytest.approx(ctrl.config.max_step)
    ctrl.set_max_step(5e-4)
    assert ctrl.max_step == 5e-4
    q = ctrl.step(spec.zero(), [0.04, 0.0, 0.12])
    assert np.abs(q).max() <= 5e-4 + 1e-12  # the first step moves at most one trust region
    with pytest.raises(ValueError, match="max_step"):
        ctrl.set_max_step(-1.0)
    ctrl.set_max_step(None)
    assert ctrl.max_step is None


class _SaggingModel:
    """A stand-in for a learned model: the kinematic backbone pulled down and sideways in
    proportion to arc position (a crude sag), so it differs from the kinematic model by ~mm."""

    def __init__(self, spec):
        self.spec = spec

    def backbone(self, q, points_per_segment=10):
        pts = cwbc.backbone(self.spec, q, points_per_segment)
        frac = np.arange(1, pts.shape[-2] + 1) / pts.shape[-2]
        return pts + frac[:, None] * np.array([0.004, 0.0, -0.006])


def test_mppi_plans_with_a_given_model(spec):
    model = _SaggingModel(spec)
    target = np.array([0.03, 0.02, 0.12])

    def final_error(use_model):
        ctrl = MPPI(spec, MPPIConfig(seed=0), model=model if use_model else None)
        q = spec.zero()
        for _ in range(40):
            q = ctrl.step(q, target)
        return np.linalg.norm(model.backbone(q)[-1] - target)  # scored on the "real" robot

    assert final_error(True) < 5e-4
    assert final_error(False) > 5e-3  # the kinematic model misses by the sag


def test_model_must_match_the_robot(spec):
    with pytest.raises(ValueError, match="different robot"):
        MPPI(spec, MPPIConfig(**SMALL), model=_SaggingModel(SPECS["three-unequal"]))
    with pytest.raises(ValueError, match="backbone"):
        MPPI(spec, MPPIConfig(**SMALL), model=object())


def test_warm_start_plan_is_sampled_around(spec):
    # a plan that already holds the target: with tiny noise the first command follows it
    target_q = np.zeros(9)
    target_q[1] = 1e-3
    target = cwbc.tip(spec, target_q)
    ctrl = MPPI(spec, MPPIConfig(samples=64, horizon=6, noise_sigma=1e-9, lq_guide=0.0, seed=0))
    ctrl.warm_start(np.tile(target_q, (6, 1)))
    q = ctrl.step(spec.zero(), np.tile(target, (6, 1)))
    np.testing.assert_allclose(q, target_q, atol=1e-6)
    with pytest.raises(ValueError, match=r"shape \(6, 9\)"):
        ctrl.warm_start(np.zeros((5, 9)))
