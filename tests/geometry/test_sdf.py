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


def test_raised_grid_is_the_field_plus_a_constant(rng):
    """A raised grid is the field plus the lift, inside the box and beyond it, through both
    lookups; its Lipschitz bound and clear radii are the field's, the original is untouched, and
    lifts add up (a raised view of a raised or translated view)."""
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.002, source_lipschitz=1.0)
    p = np.concatenate([_shell_points(rng, 60), HI + rng.uniform(0.0, 0.01, (6, 3))])
    before = g(p)
    up = g.raised(0.0015)
    np.testing.assert_allclose(up(p), g(p) + 0.0015, rtol=0, atol=1e-15)
    np.testing.assert_allclose(up.at_columns(np.ascontiguousarray(p.T)), g(p) + 0.0015, rtol=0, atol=1e-15)
    assert up.lipschitz == g.lipschitz
    np.testing.assert_array_equal(up.clear_radius(p, np.full(len(p), 0.003)), g.clear_radius(p, np.full(len(p), 0.003)))
    np.testing.assert_allclose(up.raised(-0.0005)(p), g(p) + 0.001, rtol=0, atol=1e-15)
    off = np.array([0.001, 0.0, -0.002])
    np.testing.assert_allclose(g.translated(off).raised(0.001)(p + off), g(p) + 0.001, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(g.raised(0.0)(p), g(p))  # no lift: the same values, bit for bit
    np.testing.assert_array_equal(g(p), before)  # the original keeps its values
    with pytest.raises(ValueError, match="lift"):
        g.raised(float("nan"))


def _slopes(g: GridSDF, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(g(a) - g(b)) / np.linalg.norm(a - b, axis=-1)


def test_trilinear_grid_of_a_distance_can_change_faster_than_1_and_its_bound_covers_it():
    """f = min(h, |p - o|) is 1-Lipschitz, but on its grid the cell at o rises by h along all
    three edges from o, so the interpolant climbs the cell's diagonal at sqrt(3): a screen that
    assumed 1 would skip near points.  The grid's own bound covers it (and is at most sqrt(3 + 1)
    for any 1-Lipschitz field)."""
    h = 0.002
    o = np.zeros(3)
    g = GridSDF.sample(lambda p: np.minimum(h, np.linalg.norm(p - o, axis=-1)), o, o + 10 * h, h)
    eps = 1e-6 * h  # the slope at the corner is sqrt(3), falling off as 1 - eps / h into the cell
    a, b = o[None], o + np.full((1, 3), eps)
    slope = float(_slopes(g, a, b)[0])
    assert slope == pytest.approx(np.sqrt(3.0), rel=1e-5)
    assert g.interior_lipschitz() == pytest.approx(np.sqrt(3.0), rel=1e-12)
    assert slope <= g.lipschitz <= 2.0 + 1e-12
    assert SDFObstacle(g).lipschitz == g.lipschitz  # an obstacle over the grid takes the grid's bound
    assert SDFObstacle(g, lipschitz=5.0).lipschitz == 5.0


def test_grid_lipschitz_bounds_every_pair_inside_and_outside_its_box(rng):
    """Random pairs of points (some of them outside the box, where the grid subtracts the
    distance to the box): no slope exceeds the bound."""
    s = Sphere(CENTER, RADIUS)
    g = GridSDF.sample(s.distance, LO, HI, 0.004)
    a = rng.uniform(LO - 0.01, HI + 0.01, size=(20000, 3))
    b = a + rng.normal(size=(20000, 3)) * rng.uniform(1e-5, 0.01, size=(20000, 1))
    slopes = _slopes(g, a, b)
    assert slopes.max() <= g.lipschitz * (1 + 1e-9)
    assert slopes.max() > 1.0  # the bound is needed: the interpolant is steeper than the field
    assert 1.0 <= g.interior_lipschitz() <= np.sqrt(3.0) + 1e-12


def test_lazy_grid_takes_the_worst_case_of_its_source():
    from cwbc.geometry import LazyGridSDF

    def fill(nodes):
        return nodes, np.zeros(nodes.shape[0])

    assert LazyGridSDF(np.zeros(3), 0.001, (4, 4, 4), fill).lipschitz == pytest.approx(2.0)
    assert LazyGridSDF(np.zeros(3), 0.001, (4, 4, 4), fill, source_lipschitz=2.0).lipschitz == pytest.approx(
        np.sqrt(13.0)
    )
    with pytest.raises(ValueError, match="source_lipschitz"):
        LazyGridSDF(np.zeros(3), 0.001, (4, 4, 4), fill, source_lipschitz=0.0)


def test_clear_radius_is_safe_and_beats_the_factor_for_a_known_source(rng):
    """Around random points (some near the box's faces), every point y within the clear radius
    of x keeps ``f(y) >= f(x) - drop``, for the sphere's grid with and without its source's
    constant, and for the steep corner grid; with the source known, a drop of a few centimetres
    gets nearly drop / 1 instead of drop / lipschitz (the slack is additive, sqrt(3) h)."""
    s = Sphere(CENTER, RADIUS)
    h = 0.004
    known = GridSDF.sample(s.distance, LO, HI, h, source_lipschitz=1.0)
    unknown = GridSDF.sample(s.distance, LO, HI, h)
    corner = GridSDF.sample(lambda p: np.minimum(h, np.linalg.norm(p - LO, axis=-1)), LO, LO + 10 * h, h, 1.0)
    # a plane falling along x + y: beyond the +x face the grid falls by the distance to the box
    # on top, sqrt(1.5) times as fast along (1, 1/sqrt(2), 0), which a ball may only reach
    # where it leaves the box
    diag = GridSDF.sample(lambda p: 0.05 - (p[..., 0] + p[..., 1]) / np.sqrt(2.0), LO, HI, 0.001, 1.0)
    steep = np.array([1.0, 1.0 / np.sqrt(2.0), 0.0]) / np.sqrt(1.5)
    for g in (known, unknown, corner, diag):
        x = rng.uniform(g.origin - 0.002, g._hi + 0.002, size=(400, 3))
        x[:100, 0] = g._hi[0] - rng.uniform(0.0, 0.01, size=100)  # near the +x face, inside
        drop = rng.uniform(0.0, 0.03, size=400)
        rad = g.clear_radius(x, drop)
        u = rng.normal(size=(400, 50, 3))
        u *= (rng.uniform(0.0, 1.0, size=(400, 50, 1)) ** (1 / 3)) / np.linalg.norm(u, axis=-1, keepdims=True)
        u[:, 0] = steep  # the ball's edge along the steepest way out
        y = x[:, None] + np.maximum(rad, 0.0)[:, None, None] * u  # in the balls
        assert np.all(g(y) >= g(x)[:, None] - drop[:, None] - 1e-12)
    inside = np.broadcast_to(CENTER, (1, 3))
    big = np.array([0.02])
    assert unknown.clear_radius(inside, big)[0] == pytest.approx(0.02 / unknown.lipschitz)
    assert known.clear_radius(inside, big)[0] == pytest.approx(0.02 - np.sqrt(3.0) * h)  # room: 30 mm
    assert known.clear_radius(inside, big)[0] > 0.02 / known.lipschitz
