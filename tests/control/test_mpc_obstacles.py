"""The aggregated (KS) clearance rows of the gradient MPC: every original (step, point, obstacle)
clearance constraint holds on the returned plan, and with inactive obstacles the solution is the
one of the per-point NLP."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec, backbone
from cwbc.control import CostWeights, ObstacleSet
from cwbc.control.gradient_mpc import GradientMPC, MPCConfig
from cwbc.model.symbolic import symbolic_model

T = 10
W = CostWeights()
CLEARANCE = W.clearance + W.clearance_margin


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.default()


def _spheres(c0, c1, r):
    """Two spheres moving linearly from c0 to c1 (each (2, 3)) over the horizon."""
    c = np.linspace(np.asarray(c0, float), np.asarray(c1, float), T)  # (T, 2, 3)
    return ObstacleSet(sphere_centers=c, sphere_radii=r)


def _pair_distances(spec, ctrl, q, obs):
    """Signed distances (T, m, 2) of every backbone point of the plan to both spheres, the points
    predicted by the linear model at q (the model the NLP plans with)."""
    pps = ctrl.config.points_per_segment
    x0 = backbone(spec, q, pps).reshape(-1)
    J = symbolic_model(spec, pps).jacobian(q).full()
    X = (x0 + (ctrl.plan - q) @ J.T).reshape(T, -1, 1, 3)  # (T, m, 1, 3)
    c = obs.sphere_centers[:, None, :, :]  # (T, 1, 2, 3)
    return np.linalg.norm(X - c, axis=-1) - obs.sphere_radii


PROBLEMS = [  # (target, sphere centres at t = 0 and t = T - 1): the target inside or beside a sphere
    ([0.0, 0.05, 0.1], [[0.0, 0.05, 0.1], [0.05, -0.03, 0.12]], [[0.0, 0.045, 0.1], [0.04, -0.03, 0.12]]),
    ([0.05, 0.0, 0.12], [[0.05, 0.0, 0.12], [-0.04, 0.0, 0.08]], [[0.045, 0.0, 0.12], [-0.04, 0.01, 0.08]]),
    ([0.03, 0.03, 0.13], [[0.02, 0.02, 0.11], [0.0, -0.05, 0.1]], [[0.02, 0.025, 0.11], [0.0, -0.05, 0.1]]),
]


@pytest.mark.parametrize("target, c0, c1", PROBLEMS)
def test_ks_rows_keep_every_point_clear(spec, target, c0, c1):
    obs = _spheres(c0, c1, [0.01, 0.01])
    cfg = MPCConfig(model="linear", clearance_rows="ks")
    ctrl = GradientMPC(spec, cfg, W)
    q = spec.zero()
    closest = np.inf
    for _ in range(12):
        q_next = ctrl.step(q, target, obstacles=obs)
        assert ctrl.info.success, ctrl.info.status
        d = _pair_distances(spec, ctrl, q, obs)
        assert d.shape == (T, 30, 2)  # all 600 pairs
        s = ctrl.info.max_slack_m  # the soft constraint: clearance - slack (0 while it can be kept)
        assert d.min() >= CLEARANCE - s - 1e-6
        closest = min(closest, float(d.min()) + s)
        q = q_next
    # the constraint became active, and the soft minimum was at most log(m) / rho conservative
    assert closest <= CLEARANCE + np.log(30) / cfg.ks_rho + 1e-6


def test_ks_equals_per_point_rows_where_the_obstacles_are_inactive(spec):
    obs = _spheres([[0.2, 0.2, 0.0], [-0.2, -0.2, 0.3]], [[0.2, 0.19, 0.0], [-0.2, -0.19, 0.3]], [0.01, 0.02])
    q = spec.zero()
    plans = {}
    for rows in ("points", "ks", None):
        cfg = MPCConfig(model="linear", clearance_rows=rows or "points", tol=1e-10)  # tight: the plan is flat late
        ctrl = GradientMPC(spec, cfg, W)
        ctrl.step(q, [0.04, 0.0, 0.13], obstacles=None if rows is None else obs)
        assert ctrl.info.success, ctrl.info.status
        if rows is not None:
            assert _pair_distances(spec, ctrl, q, obs).min() > CLEARANCE + 0.05  # inactive
        plans[rows] = ctrl.plan
    # equal to solver tolerance, and to the plan without obstacles
    np.testing.assert_allclose(plans["ks"], plans["points"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(plans["ks"], plans[None], rtol=0, atol=1e-7)


def test_ks_nonlinear_model_keeps_the_clearance(spec):
    obs = _spheres([[0.0, 0.05, 0.1], [0.05, -0.03, 0.12]], [[0.0, 0.045, 0.1], [0.04, -0.03, 0.12]], [0.01, 0.01])
    ctrl = GradientMPC(spec, MPCConfig(clearance_rows="ks"), W)
    q = spec.zero()
    for _ in range(10):
        q = ctrl.step(q, [0.0, 0.05, 0.1], obstacles=obs)
        assert ctrl.info.success, ctrl.info.status
        X = backbone(spec, ctrl.plan, 10)  # (T, m, 3) under the exact model
        d = np.linalg.norm(X[:, :, None] - obs.sphere_centers[:, None], axis=-1) - obs.sphere_radii
        assert d.min() >= CLEARANCE - 1e-6 - ctrl.info.max_slack_m


def test_clearance_rows_validation():
    with pytest.raises(ValueError, match="clearance_rows"):
        MPCConfig(clearance_rows="sum")
    with pytest.raises(ValueError, match="ks_rho"):
        MPCConfig(ks_rho=0.0)
