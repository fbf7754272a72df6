"""The clearance metric the simulations report and the distance the controllers see agree on
the same backbones and obstacles.

The metric (:func:`cwbc.sim.obstacles.sphere_clearance`, from
:func:`cwbc.geometry.sphere_distances`) sums squares with ``np.linalg.norm``; the controllers'
:class:`cwbc.geometry.ObstacleSet` with ``np.einsum``, the MPPI cost's fast path through the
expansion ``|p|^2 - 2 p.c + |c|^2``, the gradient MPC through CasADi.  They agree to rounding.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import cwbc
from cwbc.geometry import ObstacleSet, Sphere, as_obstacle_set, sphere_distances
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
    np.testing.assert_allclose(controller.min_distance(bb), metric, rtol=0, atol=TOL["same_code_m"])
    np.testing.assert_allclose(controller.distances(bb).min(axis=-2), per_sphere, rtol=0, atol=TOL["same_code_m"])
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


def test_sphere_distances_is_the_metric_formula():
    p = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]])
    c = np.array([[[0.05, 0.0, 0.1], [0.0, -0.2, 0.0]]])
    d = sphere_distances(p, c, [0.01, 0.05])  # (1, 2 points, 2 spheres)
    np.testing.assert_allclose(d, [[[np.hypot(0.05, 0.1) - 0.01, 0.15], [0.04, np.hypot(0.2, 0.1) - 0.05]]], atol=1e-15)
    want = ObstacleSet(sphere_centers=c, sphere_radii=[0.01, 0.05]).distances(p)
    np.testing.assert_allclose(d, want, rtol=0, atol=TOL["same_code_m"])
