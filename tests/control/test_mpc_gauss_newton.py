"""The Gauss-Newton Hessian of the gradient MPC (``MPCConfig(hessian="gauss-newton")``): equal to
the exact Hessian where the residuals vanish (the dropped term is residual-weighted model
curvature) and, with the linear model, everywhere; positive semi-definite; and the solver built
on it converges to the exact-Hessian solution, keeping every clearance row."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec, backbone
from cwbc.control import CostWeights, ObstacleSet
from cwbc.control.gradient_mpc import GradientMPC, MPCConfig
from cwbc.control.gradient_mpc.config import _MM

T = 10
W = CostWeights()
CLEARANCE = W.clearance + W.clearance_margin
TARGET = np.array([0.04, 0.0, 0.13])


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.default()


def _spheres(c0, c1, r):
    """Two spheres moving linearly from c0 to c1 (each (2, 3)) over the horizon."""
    c = np.linspace(np.asarray(c0, float), np.asarray(c1, float), T)
    return ObstacleSet(sphere_centers=c, sphere_radii=r)


def _hessian(ctrl, q, ref, sref, obs, U, lam_g=0.0):
    """The solver's Hessian of the Lagrangian (full, symmetric) at the plan U (T, nq), with
    objective multiplier 1 and all constraint multipliers lam_g."""
    ks = 0 if obs is None else obs.n_spheres
    sol = ctrl._solver(ks, 0, False)
    x_cur = backbone(ctrl.spec, q, ctrl.pps)
    p = ctrl._params(sol, q, np.broadcast_to(ref, (T, 3)), sref, obs, x_cur, U)
    z = np.concatenate([U.reshape(-1) * _MM, np.zeros(sol.n_s)])
    n_g = sol.g_block * T
    H = sol.solver.get_function("nlp_hess_l")(z, p, 1.0, np.full(n_g, lam_g)).full()
    return np.triu(H) + np.triu(H, 1).T  # IPOPT's function returns the upper triangle


@pytest.mark.parametrize("model", ["nonlinear", "linear"])
def test_equals_exact_hessian_where_the_residuals_vanish(spec, model):
    """Hold q with the references at the held robot's tip and backbone: every residual is zero,
    so the exact Hessian of the objective is the Gauss-Newton one (the posture and smoothness
    terms are quadratic in q and enter both exactly)."""
    rng = np.random.default_rng(1)
    q = rng.uniform(spec.q_min, spec.q_max) * 0.5
    x = backbone(spec, q, 10)
    U = np.tile(q, (T, 1))
    H = {}
    for h in ("exact", "gauss-newton"):
        ctrl = GradientMPC(spec, MPCConfig(model=model, hessian=h), W)
        H[h] = _hessian(ctrl, q, x[-1], np.broadcast_to(x, (T,) + x.shape), None, U)
    scale = np.abs(H["exact"]).max()
    assert scale > 0
    np.testing.assert_allclose(H["gauss-newton"], H["exact"], rtol=0, atol=1e-9 * scale)


def test_differs_from_exact_away_from_zero_residuals_and_is_psd(spec):
    """Away from the references the model's curvature enters the exact Hessian (indefinite in
    general) but not the Gauss-Newton one, which stays positive semi-definite; with the linear
    model (no model curvature) the two agree at any point."""
    rng = np.random.default_rng(2)
    q = rng.uniform(spec.q_min, spec.q_max) * 0.5
    U = q + rng.uniform(-3e-3, 3e-3, (T, spec.nq))
    H = {}
    for model in ("nonlinear", "linear"):
        for h in ("exact", "gauss-newton"):
            ctrl = GradientMPC(spec, MPCConfig(model=model, hessian=h), W)
            H[model, h] = _hessian(ctrl, q, TARGET, None, None, U)
    gn, ex = H["nonlinear", "gauss-newton"], H["nonlinear", "exact"]
    scale = np.abs(ex).max()
    assert np.abs(gn - ex).max() > 1e-3 * scale  # the residual-weighted model curvature
    assert np.linalg.eigvalsh(gn).min() >= -1e-9 * scale
    np.testing.assert_allclose(H["linear", "gauss-newton"], H["linear", "exact"], rtol=0, atol=1e-9 * scale)


def _distances(spec, plan, obs):
    """Signed distances (T, m, k) of every backbone point of a plan (exact model) to every sphere."""
    X = backbone(spec, plan, 10)  # (T, m, 3)
    c = np.broadcast_to(obs.sphere_centers, (T, obs.n_spheres, 3))
    return np.linalg.norm(X[:, :, None] - c[:, None], axis=-1) - obs.sphere_radii


class _Paired:
    """Runs the Gauss-Newton and the exact-Hessian MPC on the same closed loop (the first one
    acts) and records how far their plans are apart and the clearance of the Gauss-Newton plans."""

    def __init__(self, spec, rows):
        self.spec = spec
        self.gn = GradientMPC(spec, MPCConfig(clearance_rows=rows, hessian="gauss-newton"), W)
        self.ex = GradientMPC(spec, MPCConfig(clearance_rows=rows), W)
        self.config = self.gn.config
        self.diff, self.margin = [], []

    @property
    def info(self):
        return self.gn.info

    def reset(self, seed=None):
        self.gn.reset()
        self.ex.reset()

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        self.ex.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        out = self.gn.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        for c in (self.gn, self.ex):
            assert c.info.success, c.info.status
        self.diff.append(np.abs(self.gn.plan - self.ex.plan).max())
        assert isinstance(obstacles, ObstacleSet)  # what the runner hands the controllers
        d = _distances(self.spec, self.gn.plan, obstacles)
        assert d.shape == (T, 30, 2)  # every (step, point, sphere) pair
        self.margin.append(d.min() + self.gn.info.max_slack_m - CLEARANCE)
        return out


def test_converges_to_the_exact_hessian_solution_past_moving_spheres(spec):
    """The obstacles scenario (two oscillating spheres), nonlinear model, KS clearance rows (the
    per-point rows behave the same, measured in the docs): the Gauss-Newton solves
    converge on their own, to the exact-Hessian solver's plans (to the tolerance the solutions are
    determined with: the robot is redundant), and every plan keeps the clearance in all 600
    (step, point, sphere) pairs; the constraint is active on the way."""
    from cwbc.sim import SimConfig, get_scenario, run_trial

    setup = get_scenario("obstacles").trial(spec, np.random.default_rng(0), 2.0)
    pair = _Paired(spec, "ks")
    run_trial(spec, setup, pair, config=SimConfig(check_reachability=False))
    assert pair.gn.exact_fallbacks == 0
    assert max(pair.diff) < 3e-5
    assert min(pair.margin) >= -1e-6
    assert min(pair.margin) < np.log(30) / 1000.0 + 1e-3  # active (up to the KS bound)


@pytest.mark.slow  # minutes of IPOPT solves on the 2-core CI machine (make test-slow)
def test_a_pressed_clearance_falls_back_to_the_exact_hessian(spec):
    """A target beside a sphere that the body must stay 21 mm from (large residuals at the
    solution): Gauss-Newton converges slowly there, the step is redone with the exact Hessian,
    and every step still ends converged with every clearance pair kept."""
    c0 = np.array([[0.03, 0.0, 0.105], [-0.02, 0.04, 0.1]])
    obs = _spheres(c0, c0 + [[0.005, 0.005, 0.0], [0.0, -0.005, 0.0]], [0.01, 0.01])
    ctrl = GradientMPC(spec, MPCConfig(clearance_rows="ks", hessian="gauss-newton", gn_retry_after=2), W)
    q = spec.zero()
    flagged, used = [], []
    for k in range(6):
        ref = TARGET + 0.01 * np.array([np.cos(0.3 * k), np.sin(0.3 * k), 0.0])
        q = ctrl.step(q, ref, obstacles=obs)
        assert ctrl.info.success, ctrl.info.status
        flagged.append(ctrl.info.exact_fallback)
        used.append(ctrl.info.hessian)
        assert _distances(spec, ctrl.plan, obs).min() >= CLEARANCE - 1e-6 - ctrl.info.max_slack_m
    assert ctrl.exact_fallbacks == sum(flagged) >= 1
    assert sum(ctrl.status_counts.values()) == 6  # one final status per step
    # a fallback holds the exact Hessian for the next gn_retry_after = 2 steps, then Gauss-Newton is tried
    k = flagged.index(True)
    assert used[k : k + 3] == ["exact"] * len(used[k : k + 3])
    assert not any(flagged[k + 1 : k + 3])
    if k + 3 < 6:
        assert flagged[k + 3] or used[k + 3] == "gauss-newton"
    ctrl.reset()  # forgets the hold with the warm start
    ctrl.step(spec.zero(), TARGET)  # free space: Gauss-Newton converges
    assert ctrl.info.hessian == "gauss-newton" and not ctrl.info.exact_fallback


def test_hessian_validation():
    with pytest.raises(ValueError, match="hessian"):
        MPCConfig(hessian="bfgs")
    with pytest.raises(ValueError, match="gn_max_iter"):
        MPCConfig(gn_max_iter=0)
    with pytest.raises(ValueError, match="gn_retry_after"):
        MPCConfig(gn_retry_after=-1)


@pytest.mark.slow  # minutes of IPOPT solves on the 2-core CI machine (make test-slow)
def test_capsules_sdf_and_a_casadi_model(spec):
    """The other obstacle kinds (sphere + capsule, a linearized SDF wall) and the MX graph of a
    model given as CasADi functions: the Gauss-Newton MPC converges on every step to the plans
    of the exact-Hessian one, without falling back."""
    from cwbc.control import SDFObstacle
    from cwbc.model.symbolic import symbolic_model

    caps = ObstacleSet(
        sphere_centers=np.linspace([0.03, 0.03, 0.12], [0.02, 0.03, 0.12], T)[:, None, :],
        sphere_radii=[0.005],
        capsule_a=[[-0.05, -0.04, 0.1]],
        capsule_b=[[0.05, -0.04, 0.1]],
        capsule_radii=[0.004],
    )
    wall = SDFObstacle(lambda p: 0.05 - p[..., 0], name="wall x < 0.05")
    cases = [(caps, TARGET, None), (wall, [0.07, 0.0, 0.12], None), (caps, TARGET, symbolic_model(spec, 10))]
    for obs, target, model in cases:
        plans = {}
        for h in ("exact", "gauss-newton"):
            ctrl = GradientMPC(spec, MPCConfig(hessian=h), W, model=model)
            q = spec.zero()
            for _ in range(6):
                q = ctrl.step(q, target, obstacles=obs)
                assert ctrl.info.success, (h, ctrl.info.status)
            plans[h] = ctrl.plan
        assert ctrl.exact_fallbacks == 0 and ctrl.info.hessian == "gauss-newton"  # its own solves
        np.testing.assert_allclose(plans["gauss-newton"], plans["exact"], rtol=0, atol=3e-5)
