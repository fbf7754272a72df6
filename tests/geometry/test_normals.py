"""Normals of cwbc.geometry against analytic normals: spheres, capsules, sets (closed form) and
the finite-difference normals of signed-distance fields."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.geometry import NORMAL_STEP, Capsule, ObstacleSet, SDFObstacle, Sphere, fd_normals


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _perpendicular_units(rng: np.random.Generator, axis: np.ndarray, n: int) -> np.ndarray:
    w = rng.normal(size=(n, 3))
    w -= np.outer(w @ axis, axis)
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def test_sphere_normal_is_the_radial_direction(rng, tol):
    c = np.array([0.01, -0.02, 0.1])
    s = Sphere(c, 0.01)
    u = _unit_vectors(rng, 200)
    dist = rng.uniform(0.001, 0.05, size=(200, 1))  # inside and outside the surface
    p = c + dist * u
    np.testing.assert_allclose(s.normal(p), u, atol=tol["analytic_m"] / 0.001)
    np.testing.assert_array_equal(s.normal(c), np.zeros(3))  # undefined at the centre: zero


def test_capsule_normal_beside_and_beyond_the_segment(rng, tol):
    a, b = np.array([0.0, 0.01, 0.02]), np.array([0.03, -0.01, 0.09])
    cap = Capsule(a, b, 0.004)
    axis = (b - a) / np.linalg.norm(b - a)
    # beside the segment: the normal is perpendicular to the axis
    w = _perpendicular_units(rng, axis, 100)
    t = rng.uniform(0.05, 0.95, size=(100, 1))
    p = a + t * (b - a) + rng.uniform(0.001, 0.03, size=(100, 1)) * w
    np.testing.assert_allclose(cap.normal(p), w, atol=1e-9)
    # beyond b (and beyond a): radial from the end point
    u = _unit_vectors(rng, 100)
    u[u @ axis < 0.1] *= -1.0
    u = u[u @ axis > 0.1]
    np.testing.assert_allclose(cap.normal(b + 0.02 * u), u, atol=1e-9)
    np.testing.assert_allclose(cap.normal(a - 0.02 * u), -u, atol=1e-9)
    # on the segment (an end point, exactly representable): zero
    np.testing.assert_array_equal(cap.normal(a), np.zeros(3))


def test_set_normal_is_the_nearest_obstacles(rng):
    shapes = [
        Sphere([0.02, 0.0, 0.05], 0.01),
        Sphere([-0.03, 0.01, 0.1], 0.005),
        Capsule([0.0, 0.04, 0.0], [0.0, 0.04, 0.12], 0.008),
    ]
    obs = ObstacleSet.from_shapes(shapes)
    pts = rng.normal(size=(3, 50, 3)) * 0.05
    per_d = np.stack([s.distance(pts) for s in shapes], axis=-1)
    per_n = np.stack([s.normal(pts) for s in shapes], axis=-2)
    want = np.take_along_axis(per_n, per_d.argmin(-1)[..., None, None], axis=-2)[..., 0, :]
    np.testing.assert_allclose(obs.normal(pts), want, atol=1e-12)
    np.testing.assert_allclose(obs.normal(pts[0, 0]), want[0, 0], atol=1e-12)  # a single point
    assert np.all(ObstacleSet.empty().normal(pts) == 0.0)


def test_moving_set_normal_per_step(rng):
    T = 4
    centers = rng.normal(size=(T, 2, 3)) * 0.05
    obs = ObstacleSet(sphere_centers=centers, sphere_radii=[0.01, 0.02])
    pts = rng.normal(size=(5, T, 6, 3)) * 0.05
    n = obs.normal(pts)
    assert n.shape == pts.shape
    for t in range(T):
        np.testing.assert_allclose(n[:, t], obs.at(t).normal(pts[:, t]), atol=1e-15)


def test_fd_normals_of_a_field_match_the_analytic_normals(rng, tol):
    """One finite-difference routine (step NORMAL_STEP) for fields without a closed form:
    against the sphere's and the capsule's analytic normals."""
    assert NORMAL_STEP == 1e-6
    for shape in (Sphere([0.01, 0.0, 0.1], 0.02), Capsule([0.0, 0.0, 0.05], [0.02, 0.01, 0.12], 0.006)):
        sdf = SDFObstacle(shape.distance, name=type(shape).__name__)
        pts = rng.normal(size=(40, 3)) * 0.03 + [0.0, 0.0, 0.09]
        np.testing.assert_allclose(sdf.normal(pts), shape.normal(pts), atol=tol["jac_central_vs_exact_rel"])
        np.testing.assert_allclose(
            fd_normals(shape.distance, pts), shape.normal(pts), atol=tol["jac_central_vs_exact_rel"]
        )


def test_sdf_linearize_is_exact_at_the_point_and_first_order_near_it(rng):
    s = Sphere([0.0, 0.0, 0.1], 0.01)
    sdf = SDFObstacle(s.distance)
    p = rng.normal(size=(20, 3)) * 0.03 + [0.0, 0.0, 0.1]
    n, b = sdf.linearize(p)
    np.testing.assert_allclose(np.einsum("ni,ni->n", n, p) + b, s.distance(p), atol=1e-15)
    for eps in (1e-3, 5e-4):  # error of the first-order model: second order in the step
        dp = eps * _unit_vectors(rng, 20)
        err = np.abs(np.einsum("ni,ni->n", n, p + dp) + b - s.distance(p + dp))
        r = np.linalg.norm(p - s.center, axis=1)
        assert np.all(err <= eps**2 / r + 1e-12)


@pytest.mark.parametrize("make", [lambda: Sphere([0, 0, 0], 0.01), lambda: Capsule([0, 0, 0], [0, 0, 0.1], 0.01)])
def test_normal_validates_points(make):
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        make().normal(np.zeros((4, 2)))
