"""The clearance metric the simulations report and the distance the controllers see agree on
the same backbones and obstacles.

The metric (:func:`cwbc.sim.obstacles.sphere_clearance`) is :class:`cwbc.geometry.ObstacleSet`'s
distance, the controllers' own: equal to the bit.  The MPPI cost's fast path (the expansion
``|p|^2 - 2 p.c + |c|^2``) and the gradient MPC (CasADi) agree with it to rounding.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import cwbc
from cwbc.geometry import Sphere, as_obstacle_set
from cwbc.sim.obstacles import dynamic_obstacles, sphere_clearance, to_controller_obstacles

from ..conftest import TOL


def _backbones(spec, rng, n, pps):
    q = rng.uniform(spec.q_min, spec.q_max, size=(n, spec.nq))
    return np.asarray(cwbc.backbone(spec, q, pps))  # (n, m, 3)


def test_metric_and_controller_distance_agree_on_random_backbones(rng, tol):
    spec = cwbc.RobotSpec.default()
    bb = _backbones(spec, rng, 20, 50)  # the runner's dense clearance backbone
    centers = rng.normal(size=(20, 3, 3)) * 0.04 + [0.0, 0.0, 0.1]  # one set per backbone
    radius = np.array([0.01, 0.005, 0.015])
    metric = sphere_clearance(bb, centers, radius)  # (20,)
    per_sphere = sphere_clearance(bb, centers, radius, per_sphere=True)  # (20, 3)
    controller = to_controller_obstacles(centers, radius)  # batch shape (20,)
    np.testing.assert_array_equal(controller.min_distance(bb), metric)  # the same code
    np.testing.assert_array_equal(controller.distances(bb).min(axis=-2), per_sphere)
    far = metric > 1e-3
    np.testing.assert_allclose(controller.min_over_points(bb)[far], metric[far], rtol=0, atol=TOL["expanded_sphere_m"])
    for k in range(3):  # the controller's obstacle argument as the live view passes it: Sphere objects
        static = as_obstacle_set([Sphere(c, r) for c, r in zip(centers[k], radius)])
        np.testing.assert_allclose(static.min_distance(bb[k]), metric[k], rtol=0, atol=TOL["same_code_m"])
        x = ca.SX.sym("x", 3, bb.shape[1])
        d = np.array(ca.Function("d", [x], [static.casadi_distance(x)])(bb[k].T))
        np.testing.assert_allclose(d.min(), metric[k], rtol=0, atol=tol["numpy_vs_casadi_m"])


def test_metric_and_controller_agree_over_a_dynamic_obstacle_run(rng):
    spec = cwbc.RobotSpec.default()
    obs = dynamic_obstacles(np.random.default_rng(3))
    t = np.arange(40) * 0.05
    centers = obs.centers(t)  # (40, 2, 3)
    bb = _backbones(spec, rng, 40, 50)
    metric = sphere_clearance(bb, centers, obs.radius)
    np.testing.assert_allclose(obs.at(t).min_distance(bb), metric, rtol=0, atol=TOL["same_code_m"])
    np.testing.assert_allclose(obs.distance(bb, t).min(axis=-1), metric, rtol=0, atol=TOL["same_code_m"])
