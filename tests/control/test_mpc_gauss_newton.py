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
    obs = _spheres([[0.0, 0.05, 0.1], [0.05, -0.03, 0.12]], [[0.0, 0.045, 0.1], [0.04, -0.03, 0.12]], [0.01, 0.01])
    H = {}
    for model in ("nonlinear", "linear"):
        for h in ("exact", "gauss-newton"):
            ctrl = GradientMPC(spec, MPCConfig(model=model, hessian=h, clearance_rows="ks"), W)
            H[model, h] = _hessian(ctrl, q, TARGET, None, obs, U)  # lam_g = 0: the objective's part
    n_u = T * spec.nq
    gn, ex = H["nonlinear", "gauss-newton"], H["nonlinear", "exact"]
    scale = np.abs(ex[:n_u, :n_u]).max()  # the actuation block (the slack block is far larger)
    assert np.abs(gn - ex)[:n_u, :n_u].max() > 1e-3 * scale  # the residual-weighted model curvature
    assert np.linalg.eigvalsh(gn).min() >= -1e-9 * scale
    np.testing.assert_allclose(H["linear", "gauss-newton"], H["linear", "exact"], rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("rows", ["ks", "points"])
def test_converges_to_the_exact_hessian_solution_and_keeps_every_row(spec, rows):
    """Closed loop past two moving spheres, nonlinear model: every solve converges, the plans
    agree with the exact-Hessian solver's to the tolerance, and all (step, point, sphere)
    distances of every plan keep the clearance (less the reported slack)."""
    obs = _spheres([[0.03, 0.0, 0.115], [-0.02, 0.04, 0.1]], [[0.035, 0.005, 0.115], [-0.02, 0.035, 0.1]], [0.01, 0.01])
    ctrls = {h: GradientMPC(spec, MPCConfig(clearance_rows=rows, hessian=h), W) for h in ("exact", "gauss-newton")}
    q = spec.zero()
    active = False
    for k in range(12):
        ref = TARGET + 0.01 * np.array([np.cos(0.3 * k), np.sin(0.3 * k), 0.0])
        for h, c in ctrls.items():
            c.step(q, ref, obstacles=obs)
            assert c.info.success, (h, k, c.info.status)
        gn = ctrls["gauss-newton"]
        np.testing.assert_allclose(gn.plan, ctrls["exact"].plan, rtol=0, atol=2e-6)
        X = backbone(spec, gn.plan, 10)  # (T, m, 3) under the exact model
        d = np.linalg.norm(X[:, :, None] - obs.sphere_centers[:, None], axis=-1) - obs.sphere_radii
        assert d.shape == (T, 30, 2)
        assert d.min() >= CLEARANCE - 1e-6 - gn.info.max_slack_m
        active |= d.min() < CLEARANCE + 5e-3
        q = gn.plan[0]
    assert active  # the constraint was near active: the test exercises it


def test_hessian_validation():
    with pytest.raises(ValueError, match="hessian"):
        MPCConfig(hessian="bfgs")
