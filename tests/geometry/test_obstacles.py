"""Obstacle geometry (cwbc.geometry): signed distances against analytic values, broadcasting
over moving obstacles, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cwbc.geometry import Capsule, ObstacleSet, SDFObstacle, Sphere, as_obstacle_set, point_segment_distance

finite = st.floats(-0.2, 0.2, allow_nan=False)
vec = st.tuples(finite, finite, finite).map(np.array)


def test_sphere_analytic():
    s = Sphere([0.01, -0.02, 0.1], 0.005)
    pts = np.array([[0.01, -0.02, 0.1], [0.01, -0.02, 0.13], [0.04, 0.02, 0.1], [0.01, -0.0225, 0.1]])
    # centre: -r; 3 cm above: 3 cm - r; 3-4-5 triangle in xy: 5 cm - r; 2.5 mm inside the surface
    want = np.array([-0.005, 0.025, 0.045, -0.0025])
    np.testing.assert_allclose(s.signed_distance(pts), want, atol=1e-15)


def test_capsule_analytic():
    c = Capsule([0.0, 0.0, 0.0], [0.0, 0.0, 0.1], 0.01)
    pts = np.array(
        [
            [0.03, 0.04, 0.05],  # beside the segment: 5 cm from the axis
            [0.0, 0.0, 0.13],  # beyond b along the axis: 3 cm from b
            [0.03, 0.0, -0.04],  # beyond a, off-axis: 5 cm from a
            [0.0, 0.005, 0.02],  # inside
        ]
    )
    want = np.array([0.05, 0.03, 0.05, 0.005]) - 0.01
    want[3] = 0.005 - 0.01
    np.testing.assert_allclose(c.signed_distance(pts), want, atol=1e-15)


def test_degenerate_capsule_is_a_sphere():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3)) * 0.05
    a = np.array([0.01, 0.02, 0.03])
    np.testing.assert_allclose(Capsule(a, a, 0.004).signed_distance(p), Sphere(a, 0.004).signed_distance(p), atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(p=vec, a=vec, b=vec)
def test_point_segment_distance_matches_dense_sampling(p, a, b):
    s = np.linspace(0.0, 1.0, 20001)[:, None]
    brute = np.min(np.linalg.norm(a + s * (b - a) - p, axis=1))
    d = point_segment_distance(p, a, b)
    # the dense sampling can only overestimate, by at most half a sample spacing
    assert d <= brute + 1e-12
    assert brute - d <= 0.5 * np.linalg.norm(b - a) / 20000 + 1e-12


@settings(max_examples=60, deadline=None)
@given(p=vec, q=vec, c=vec, r=st.floats(0.0, 0.05))
def test_sphere_distance_is_1_lipschitz(p, q, c, r):
    s = Sphere(c, r)
    assert abs(s.signed_distance(p) - s.signed_distance(q)) <= np.linalg.norm(p - q) + 1e-12


def test_set_is_min_over_members():
    rng = np.random.default_rng(1)
    shapes = [
        Sphere([0.02, 0.0, 0.05], 0.01),
        Sphere([-0.03, 0.01, 0.1], 0.005),
        Capsule([0.0, 0.04, 0.0], [0.0, 0.04, 0.12], 0.008),
    ]
    obs = ObstacleSet.from_shapes(shapes)
    pts = rng.normal(size=(4, 7, 3)) * 0.05
    per = np.stack([s.signed_distance(pts) for s in shapes], axis=-1)
    np.testing.assert_allclose(obs.distances(pts), per, atol=1e-15)
    np.testing.assert_allclose(obs.signed_distance(pts), per.min(axis=-1), atol=1e-15)
    np.testing.assert_allclose(obs.min_distance(pts), per.min(axis=(-1, -2)), atol=1e-15)
    assert len(obs) == 3 and obs.n_spheres == 2 and obs.n_capsules == 1 and obs.batch_shape == ()


def test_moving_obstacles_broadcast_over_samples_and_horizon():
    rng = np.random.default_rng(2)
    K, T, m = 5, 4, 6
    centers = rng.normal(size=(T, 2, 3)) * 0.05
    radii = np.array([0.01, 0.02])
    ca = rng.normal(size=(T, 1, 3)) * 0.05
    cb = ca + 0.03
    obs = ObstacleSet(sphere_centers=centers, sphere_radii=radii, capsule_a=ca, capsule_b=cb, capsule_radii=0.004)
    assert obs.batch_shape == (T,)
    pts = rng.normal(size=(K, T, m, 3)) * 0.05
    d = obs.signed_distance(pts)
    assert d.shape == (K, T, m)
    for t in range(T):  # reference: a static set per step, point by point
        shapes = [Sphere(centers[t, j], radii[j]) for j in range(2)] + [Capsule(ca[t, 0], cb[t, 0], 0.004)]
        for k in range(K):
            want = np.min([s.signed_distance(pts[k, t]) for s in shapes], axis=0)
            np.testing.assert_allclose(d[k, t], want, atol=1e-15)
        np.testing.assert_allclose(obs.at(t).signed_distance(pts[:, t]), d[:, t], atol=1e-15)


def test_empty_set_is_infinitely_far():
    obs = ObstacleSet.empty()
    d = obs.signed_distance(np.zeros((3, 4, 3)))
    assert d.shape == (3, 4) and np.all(np.isinf(d))
    assert as_obstacle_set([]) is None and as_obstacle_set(None) is None


def test_as_obstacle_set_accepts_shapes_and_lists():
    s = Sphere([0, 0, 0.1], 0.01)
    c = Capsule([0, 0, 0], [0, 0, 0.1], 0.01)
    assert as_obstacle_set(s).n_spheres == 1
    got = as_obstacle_set([s, c])
    assert got.n_spheres == 1 and got.n_capsules == 1
    with pytest.raises(ValueError, match="Sphere or a Capsule"):
        as_obstacle_set([s, "wall"])
    with pytest.raises(ValueError, match="obstacles must be"):
        as_obstacle_set(3.0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Sphere([0, 0, 0], -0.01), "radius must be a finite number >= 0 m"),
        (lambda: Sphere([0, np.nan, 0], 0.01), "NaN"),
        (lambda: Sphere([0, 0], 0.01), r"shape \(3,\)"),
        (lambda: Capsule([0, 0, 0], [0, 0, np.inf], 0.01), "NaN or inf"),
        (lambda: Capsule([0, 0, 0], [0, 0, 1], -1), "radius must be a finite number >= 0 m"),
        (lambda: ObstacleSet(sphere_centers=np.zeros((2, 3)), sphere_radii=[0.1]), r"shape \(2,\)"),
        (lambda: ObstacleSet(sphere_centers=np.zeros((2, 3)), sphere_radii=[0.1, -0.1]), ">= 0"),
        (lambda: ObstacleSet(sphere_centers=np.zeros((2, 2)), sphere_radii=[0.1, 0.1]), r"\(\*B, k, 3\)"),
        (lambda: ObstacleSet(sphere_centers=np.zeros((2, 3))), "sphere_radii is required"),
        (lambda: ObstacleSet(capsule_a=np.zeros((1, 3)), capsule_radii=0.1), "both capsule_a and capsule_b"),
        (
            lambda: ObstacleSet(
                sphere_centers=np.zeros((4, 1, 3)),
                sphere_radii=0.1,
                capsule_a=np.zeros((3, 1, 3)),
                capsule_b=np.ones((3, 1, 3)),
                capsule_radii=0.1,
            ),
            "do not broadcast",
        ),
    ],
)
def test_validation(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_points_validation():
    obs = ObstacleSet(sphere_centers=np.zeros((5, 1, 3)), sphere_radii=0.01)  # batch (5,)
    with pytest.raises(ValueError, match=r"\(\.\.\., m, 3\)"):
        obs.signed_distance(np.zeros((5, 4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        obs.signed_distance(np.full((5, 4, 3), np.nan))
    with pytest.raises(ValueError, match="do not broadcast"):
        obs.signed_distance(np.zeros((2, 3, 4, 3)))  # horizon axis 3 != 5
    assert obs.signed_distance(np.zeros((2, 5, 4, 3))).shape == (2, 5, 4)


def test_obstacle_set_is_immutable():
    obs = ObstacleSet(
        sphere_centers=[[0.0, 0.0, 0.1]],
        sphere_radii=[0.01],
        capsule_a=[[0.0, 0.0, 0.0]],
        capsule_b=[[0.0, 0.01, 0.0]],
        capsule_radii=0.002,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        obs.sphere_radii = np.array([0.02])  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        del obs.capsule_a
    for arr in (obs.sphere_centers, obs.sphere_radii, obs.capsule_a, obs.capsule_b, obs.capsule_radii):
        assert not arr.flags.writeable
    np.testing.assert_array_equal(obs.capsule_inv_length2, [1e4])


def test_sdf_obstacle_wraps_a_function():
    s = Sphere([0.01, 0.0, 0.1], 0.02)
    sdf = SDFObstacle(lambda p: np.linalg.norm(p - s.center, axis=-1) - s.radius, name="ball")
    pts = np.random.default_rng(3).normal(size=(4, 5, 3)) * 0.05
    np.testing.assert_allclose(sdf.signed_distance(pts), s.signed_distance(pts), atol=1e-15)
    assert as_obstacle_set(sdf) is sdf and sdf.batch_shape == ()
    with pytest.raises(ValueError, match="callable"):
        SDFObstacle(3.0)
    with pytest.raises(ValueError, match="must map points"):
        SDFObstacle(lambda p: p[..., 0].ravel()).signed_distance(pts)
    with pytest.raises(ValueError, match="NaN or inf"):
        SDFObstacle(lambda p: np.full(p.shape[:-1], np.nan)).signed_distance(pts)
