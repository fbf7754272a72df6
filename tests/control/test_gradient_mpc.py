"""Gradient MPC: same objective as MPPI, bounds, clearance, warm starts, MPPI <-> MPC seeding."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec, backbone, tip
from cwbc.control import MPPI, CostWeights, MPPIConfig, ObstacleSet, SDFObstacle, Sphere, horizon_cost
from cwbc.control.costs import tip_nullspace_projector
from cwbc.control.gradient_mpc import GradientMPC, MPCConfig, MPCFromMPPI, MPPIFromMPC

from ..conftest import SPECS

TARGET = np.array([0.04, 0.0, 0.13])


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.default()


def _run(ctrl, spec, target, n, **kw):
    q = spec.zero()
    for _ in range(n):
        q = ctrl.step(q, target, **kw)
    return q


def test_mpc_and_mppi_reach_the_same_fixed_target_within_1mm(spec):
    q_mpc = _run(GradientMPC(spec), spec, TARGET, 15)
    q_mppi = _run(MPPI(spec, MPPIConfig(seed=3)), spec, TARGET, 40)
    p_mpc, p_mppi = tip(spec, q_mpc), tip(spec, q_mppi)
    assert np.linalg.norm(p_mpc - TARGET) < 1e-3
    assert np.linalg.norm(p_mppi - TARGET) < 1e-3
    assert np.linalg.norm(p_mpc - p_mppi) < 1e-3


@pytest.mark.parametrize("shape", [False, True])
def test_objective_equals_horizon_cost(spec, shape):
    """The NLP's objective (non-obstacle terms) is horizon_cost on the exact backbones."""
    rng = np.random.default_rng(4)
    w = CostWeights(tip_metric=np.diag([1.0, 2.0, 0.5]), segment_shape_scale=(1.0, 0.0, 3.0))
    ctrl = GradientMPC(spec, MPCConfig(max_iter=3), w)
    q = rng.uniform(spec.q_min, spec.q_max) * 0.5
    ref = TARGET + rng.normal(0, 0.005, (10, 3))
    sref = backbone(spec, rng.uniform(spec.q_min, spec.q_max) * 0.5, 10) if shape else None
    ctrl.step(q, ref, shape_ref=sref)
    U = ctrl.plan
    X = backbone(spec, U, 10)
    J = np.asarray(__import__("cwbc").jacobian(spec, q, 10, method="exact"))
    S = horizon_cost(
        U[None],
        q,
        X[None],
        ref,
        w,
        shape_ref=sref,
        current_backbone=backbone(spec, q, 10),
        q_rest=0.5 * (spec.q_min + spec.q_max),
        posture_projector=tip_nullspace_projector(J[-3:]),
        points_per_segment=10,
    )
    assert ctrl.info.cost == pytest.approx(float(S[0]), rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("name", ["one", "five-unequal"])
def test_other_robots_and_bounds_never_exceeded(name):
    spec = SPECS[name]
    ctrl = GradientMPC(spec, MPCConfig(horizon=4))
    lo = spec.q_min * 0.3
    hi = spec.q_max * 0.3
    ctrl.set_bounds(lo, hi)
    far = tip(spec, spec.q_max) + 0.05  # unreachable: pushes against the bounds
    q = spec.zero()
    for _ in range(6):
        q = ctrl.step(q, far)
        assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
    assert sum(ctrl.status_counts.values()) == 6


def test_clearance_constraint_keeps_the_body_away(spec):
    sphere = Sphere([0.0, 0.05, 0.1], 0.01)
    ctrl = GradientMPC(spec)
    q = spec.zero()
    dmin = np.inf
    for _ in range(15):
        q = ctrl.step(q, [0.0, 0.05, 0.1], obstacles=[sphere])  # the target is inside the sphere
        dense = backbone(spec, q, 50)
        dmin = min(dmin, float(sphere.signed_distance(dense).min()))
        assert ctrl.info.success, ctrl.info.status
    assert dmin >= 0.02 - 5e-4


def test_moving_spheres_and_capsule(spec):
    T = 10
    c = np.linspace([0.03, 0.03, 0.12], [0.02, 0.03, 0.12], T)[:, None, :]
    obs = ObstacleSet(
        sphere_centers=c,
        sphere_radii=[0.005],
        capsule_a=[[-0.05, -0.04, 0.1]],
        capsule_b=[[0.05, -0.04, 0.1]],
        capsule_radii=[0.004],
    )
    ctrl = GradientMPC(spec)
    q = _run(ctrl, spec, TARGET, 8, obstacles=obs)
    d = obs.at(0).signed_distance(backbone(spec, q, 50)).min()
    assert d >= 0.02 - 5e-4
    assert all(k in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for k in ctrl.status_counts)


def test_sdf_obstacle_is_linearized_each_step(spec):
    wall = SDFObstacle(lambda p: 0.05 - p[..., 0], name="wall x < 0.05")  # free space: x < 0.05
    ctrl = GradientMPC(spec)
    q = _run(ctrl, spec, [0.07, 0.0, 0.12], 15, obstacles=wall)
    x = backbone(spec, q, 50)[..., 0]
    assert x.max() <= 0.05 - 0.02 + 5e-4  # clearance 0.02 from the wall


def test_warm_start_needs_fewer_iterations(spec):
    t = np.arange(1, 40) * 0.05
    refs = np.stack([0.03 * np.cos(t), 0.03 * np.sin(t), 0.13 + 0 * t], axis=1)
    its = {}
    for warm in (True, False):
        ctrl = GradientMPC(spec, MPCConfig(warm_start=warm))
        q = spec.zero()
        n = []
        for k in range(20):
            q = ctrl.step(q, refs[k : k + 10])
            n.append(ctrl.info.iterations)
        its[warm] = float(np.mean(n[3:]))
    assert its[True] < its[False]


def test_linear_model_and_sqp(spec):
    for cfg in (MPCConfig(model="linear"), MPCConfig(model="linear", solver="sqp")):
        ctrl = GradientMPC(spec, cfg)
        q = _run(ctrl, spec, TARGET, 30)
        assert np.linalg.norm(tip(spec, q) - TARGET) < 1e-3
        assert ctrl.status_counts["Solve_Succeeded"] == 30
        # the trust region (2 mm per step, auto with the linear model) holds
    ctrl = GradientMPC(spec, MPCConfig(model="linear"))
    q1 = ctrl.step(spec.zero(), TARGET)
    assert np.abs(q1).max() <= 2e-3 + 1e-12


def test_warm_starts_between_mppi_and_mpc(spec):
    for cls in (MPCFromMPPI, MPPIFromMPC):
        ctrl = cls(MPPI(spec, MPPIConfig(seed=1)), GradientMPC(spec))
        q = _run(ctrl, spec, TARGET, 40)
        assert np.linalg.norm(tip(spec, q) - TARGET) < 1e-3, cls.__name__
        assert sum(ctrl.status_counts.values()) == 40
    with pytest.raises(ValueError, match="horizon"):
        MPCFromMPPI(MPPI(spec, MPPIConfig(horizon=5)), GradientMPC(spec))


def test_guess_and_reset(spec):
    ctrl = GradientMPC(spec)
    q = ctrl.step(spec.zero(), TARGET, guess=np.zeros((10, spec.nq)))
    assert ctrl.plan.shape == (10, spec.nq)
    ctrl.reset()
    assert ctrl.plan is None
    with pytest.raises(ValueError, match="guess"):
        ctrl.step(q, TARGET, guess=np.zeros((3, spec.nq)))


def test_validation(spec):
    with pytest.raises(ValueError, match="model"):
        MPCConfig(model="quadratic")
    with pytest.raises(ValueError, match="solver"):
        MPCConfig(solver="snopt")
    with pytest.raises(ValueError, match="max_step"):
        MPCConfig(max_step=-1.0)
    with pytest.raises(ValueError, match="obstacle_mode"):
        MPCConfig(obstacle_mode="maybe")
    ctrl = GradientMPC(spec)
    with pytest.raises(ValueError, match="q must have shape"):
        ctrl.step(np.zeros(3), TARGET)
    with pytest.raises(ValueError, match="tip_ref"):
        ctrl.step(spec.zero(), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="w_tip"):
        ctrl.set_weights(w_tip=-1.0)
    with pytest.raises(ValueError):
        ctrl.set_bounds(spec.q_max, spec.q_min)
    assert MPCConfig(model="linear").trust_region == 2e-3
    assert MPCConfig().trust_region is None
    assert MPCConfig.from_dict(MPCConfig(max_step=None).to_dict()) == MPCConfig(max_step=None)


def test_custom_casadi_model_path_matches_the_default(spec):
    """A model given as CasADi functions (the learned hybrid's export API) builds an MX NLP;
    with the nominal functions it must reproduce the default controller."""
    from cwbc.model.symbolic import symbolic_model

    a = GradientMPC(spec)
    b = GradientMPC(spec, model=symbolic_model(spec, 10))
    qa = qb = spec.zero()
    for _ in range(3):
        qa = a.step(qa, TARGET, obstacles=[Sphere([0.0, 0.05, 0.1], 0.01)])
        qb = b.step(qb, TARGET, obstacles=[Sphere([0.0, 0.05, 0.1], 0.01)])
    np.testing.assert_allclose(qa, qb, atol=1e-9)
    with pytest.raises(ValueError, match="backbone"):
        GradientMPC(spec, model=object())
    with pytest.raises(ValueError, match="points_per_segment"):
        GradientMPC(spec, model=symbolic_model(spec, 5))
