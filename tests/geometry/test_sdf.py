"""Sampled SDF grids (GridSDF) against the analytic sphere: node values, second-order
convergence with the grid spacing, the conservative value outside the box, and normals."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.geometry import GridSDF, SDFObstacle, Sphere

from ..conftest import TOL

CENTER = np.array([0.01, -0.005, 0.1])
RADIUS = 0.012
LO, HI = CENTER - 0.03, CENTER + 0.03
SPACINGS = (0.004, 0.002, 0.001)


def _shell_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points 5 to 20 mm from the centre (around the surface, away from the centre's kink)."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return CENTER + rng.uniform(0.005, 0.02, size=(n, 1)) * u


def test_grid_reproduces_the_field_at_its_nodes():
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002)
    nodes = g.origin + 0.002 * np.array([[0, 0, 0], [3, 7, 11], [30, 30, 30], [10, 0, 29]])
    np.testing.assert_allclose(g(nodes), s.distance(nodes), rtol=0, atol=1e-16)
    assert g.values.shape == (31, 31, 31)


def test_grid_distance_converges_at_second_order(rng):
    """Trilinear interpolation of a smooth field errs by O(h^2): the fitted order over
    h = 4, 2, 1 mm is 2 (within TOL["fitted_order"]), and the error at 1 mm is below h^2 / (8 r_min)."""
    s = Sphere(CENTER, RADIUS)
    p = _shell_points(rng, 4000)
    err = []
    for h in SPACINGS:
        g = GridSDF.sample(s.distance, LO, HI, h)
        err.append(np.abs(g.distance(p) - s.distance(p)).max())
    order = np.polyfit(np.log(SPACINGS), np.log(err), 1)[0]
    assert abs(order - 2.0) < TOL["fitted_order"], (err, order)
    assert err[-1] <= 3 * SPACINGS[-1] ** 2 / (8 * 0.005)  # second derivative <= 1/r, r >= 5 mm


def test_grid_is_conservative_outside_its_box(rng):
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002)
    p = HI + rng.uniform(0.001, 0.02, size=(200, 3))  # beyond the far corner
    assert np.all(g(p) <= s.distance(p) + 1e-12)


def test_grid_normals_converge_to_the_analytic_normals(rng):
    """The gradient of a trilinear interpolant converges at first order: the fitted order of
    the largest normal error over h = 4, 2, 1 mm is 1 (within TOL["fitted_order"])."""
    s = Sphere(CENTER, RADIUS)
    p = _shell_points(rng, 1000)
    err = []
    for h in SPACINGS:
        n = GridSDF.sample(s.distance, LO, HI, h).normal(p)
        err.append(np.linalg.norm(n - s.normal(p), axis=1).max())
    order = np.polyfit(np.log(SPACINGS), np.log(err), 1)[0]
    assert abs(order - 1.0) < TOL["fitted_order"], (err, order)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)


def test_grid_as_an_obstacle():
    s = Sphere(CENTER, RADIUS)
    obs = SDFObstacle(GridSDF.sample(s.distance, LO, HI, 0.001), name="ball grid")
    pts = CENTER + np.array([[[0.0, 0.0, 0.02], [0.015, 0.0, 0.0]]])  # (1, 2, 3)
    np.testing.assert_allclose(obs.signed_distance(pts), s.distance(pts), atol=1e-5)
    np.testing.assert_allclose(obs.min_distance(pts), [0.003], atol=1e-5)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: GridSDF(np.zeros(3), 0.0, np.zeros((2, 2, 2))), "spacing"),
        (lambda: GridSDF(np.zeros(3), 0.001, np.zeros((2, 1, 2))), ">= 2 nodes"),
        (lambda: GridSDF.sample(lambda p: p[:, 0], [0, 0, 0], [0.01, 0.0, 0.01], 0.001), "hi must exceed lo"),
        (lambda: GridSDF.sample(lambda p: p[:, 0], [0, 0, 0], [0.01, 0.01, 0.01], -1.0), "spacing"),
    ],
)
def test_grid_validation(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_lookup_leaves_the_points_alone(rng):
    """The lookup works on its own copy of the coordinates (one point, many, outside the box)."""
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002)
    for p in (CENTER[None].copy(), _shell_points(rng, 50), HI + rng.uniform(0.0, 0.01, (5, 3))):
        keep = p.copy()
        g(p)
        assert np.array_equal(p, keep)


def test_coordinate_major_lookup_is_the_same_lookup(rng):
    """``at_columns`` of points (3, ...) gives ``__call__``'s values bit for bit, inside the box
    and beyond it, and leaves its input alone."""
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002)
    p = np.concatenate([_shell_points(rng, 60), HI + rng.uniform(0.0, 0.01, (6, 3))]).reshape(6, 11, 3)
    cols = np.ascontiguousarray(np.moveaxis(p, -1, 0))
    keep = cols.copy()
    assert np.array_equal(g.at_columns(cols), g(p))
    assert np.array_equal(cols, keep)


def test_translated_grid_is_the_moved_field(rng):
    """A translated grid is the field moved by the offset: the moved sphere's grid values, at
    the moved points the old values (to rounding), outside the box too; the original is untouched."""
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002)
    off = np.array([0.0021, -0.0013, 0.0007])
    moved = g.translated(off)
    p = np.concatenate([_shell_points(rng, 60), HI + rng.uniform(0.0, 0.01, (6, 3))])
    np.testing.assert_allclose(moved(p + off), g(p), rtol=0, atol=1e-15)
    np.testing.assert_allclose(moved.at_columns(np.ascontiguousarray((p + off).T)), g(p), rtol=0, atol=1e-15)
    # the moved grid samples the moved sphere (the grid's own interpolation error aside)
    inner = _shell_points(rng, 60)
    np.testing.assert_allclose(moved(inner + off), Sphere(CENTER + off, RADIUS).distance(inner + off), atol=2e-4)
    np.testing.assert_array_equal(g.origin, LO)
    with pytest.raises(ValueError, match="offset"):
        g.translated([0.0, np.nan, 0.0])
