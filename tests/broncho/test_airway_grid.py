"""The roadmap's sampled wall (``Airway.sdf_grid``): the lazily filled grid gives the full grid's
values bit for bit, whatever was looked up before; it computes only the part a lookup needs;
grids are reused by content, not by object."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho import Airway, Branch, Target, make_airway
from cwbc.broncho.airway import tree
from cwbc.geometry import GridSDF, LazyGridSDF, Sphere

H = 0.003  # a coarse grid keeps the full build (the reference) cheap


@pytest.fixture(scope="module")
def seeded():
    return make_airway(3)


def _queries(airway: Airway, route: list[str], rng: np.random.Generator, n: int) -> np.ndarray:
    """Points around the route's centrelines (the lumen, its wall and the tissue beside it)."""
    line = np.concatenate([airway.branch(b).points for b in route])
    return line[rng.integers(0, len(line), n)] + rng.normal(0.0, 0.008, (n, 3))


def test_lazy_grid_is_the_full_grid_bit_for_bit(seeded, rng):
    route = seeded.path_to(seeded.target("LB6").branch)
    full = seeded.sdf_grid(route, spacing=H, lazy=False)
    lazy = seeded.sdf_grid(route, spacing=H)
    assert isinstance(lazy, LazyGridSDF) and not isinstance(full, LazyGridSDF)
    p = _queries(seeded, route, rng, 4000)
    outside = full.origin - 0.01 + rng.uniform(0.0, 0.004, (200, 3))  # beyond the box's corner
    for q in (p, outside, p[:1], p[:7].reshape(7, 1, 3)):
        got = lazy(q)
        assert got.shape == q.shape[:-1]
        assert np.array_equal(got, full(q))
    # a lookup along the route computes a small part of the grid (most of the box is tissue)
    assert 0 < lazy.computed < 0.5 * full.values.size
    assert np.array_equal(lazy.fill_all(), full.values)
    assert lazy.computed == full.values.size
    # and the values are the airway's signed distance at the nodes
    i = rng.integers(0, np.array(full.values.shape), (50, 3))
    np.testing.assert_allclose(full.values[tuple(i.T)], seeded.signed_distance(full.origin + H * i, route), atol=1e-15)


def test_a_node_does_not_depend_on_what_was_looked_up_before(seeded, rng):
    """Two grids of the same route, looked up in opposite orders (different batches of chunks
    per fill), agree bit for bit wherever both computed."""
    route = seeded.path_to(seeded.target("RB1").branch)
    tree._GRID_CACHE.clear()
    a = seeded.sdf_grid(route, spacing=H)
    tree._GRID_CACHE.clear()
    b = seeded.sdf_grid(route, spacing=H)
    assert a is not b
    p1, p2 = _queries(seeded, route, rng, 3000), _queries(seeded, route, rng, 300)
    r1, r2 = a(p1), a(p2)
    s2, s1 = b(p2), b(p1)
    assert np.array_equal(r1, s1) and np.array_equal(r2, s2)
    both = a._done & b._done
    assert both.sum() > 0 and np.array_equal(a._flat[both], b._flat[both])


def test_grids_are_reused_by_content(seeded):
    route = seeded.path_to(seeded.target("RB1").branch)
    g = seeded.sdf_grid(route, spacing=H)
    assert seeded.sdf_grid(route, spacing=H) is g
    copy = Airway.from_dict(seeded.to_dict())  # another object, the same airway
    assert copy is not seeded and copy.sdf_grid(route, spacing=H) is g
    assert seeded.sdf_grid(route, spacing=H, margin=0.02) is not g
    assert seeded.sdf_grid(route[:2], spacing=H) is not g
    # a moved airway (e.g. a registration error) is another grid, whatever its seed
    shift = np.array([0.002, 0.0, 0.0])
    moved = Airway(
        tuple(Branch(b.name, b.parent, b.points + shift, b.radius) for b in seeded.branches),
        tuple(Target(t.name, t.branch, t.point + shift) for t in seeded.targets),
        seeded.scale,
    )
    gm = moved.sdf_grid(route, spacing=H)
    assert gm is not g
    p = seeded.route_centerline("RB1")[::5]
    np.testing.assert_allclose(gm(p + shift), g(p), atol=1e-12)  # the same field, moved


def test_lazy_grid_of_an_analytic_field_matches_the_sampled_grid(rng):
    s = Sphere([0.01, -0.005, 0.1], 0.012)
    lo, hi, h = np.array([-0.02, -0.035, 0.07]), np.array([0.04, 0.025, 0.13]), 0.002
    full = GridSDF.sample(s.distance, lo, hi, h)
    nodes = full.origin + h * np.stack(
        np.meshgrid(*[np.arange(n) for n in full.values.shape], indexing="ij"), axis=-1
    ).reshape(-1, 3)
    asked = []

    def fill(idx):
        asked.append(len(idx))
        return idx, s.distance(nodes[idx])

    lazy = LazyGridSDF(lo, h, full.values.shape, fill)
    p = s.center + rng.uniform(-0.02, 0.02, (500, 3))
    assert np.array_equal(lazy(p), full(p))
    assert np.array_equal(lazy(p), full(p)) and len(asked) == 1  # the second lookup computes nothing
    assert 0 < lazy.computed < full.values.size
    # a translated view shares the nodes and the fill: what it computes the original has
    off = np.array([0.003, 0.0, -0.002])
    view = lazy.translated(off)
    q = s.center + rng.uniform(-0.02, 0.02, (500, 3))
    np.testing.assert_allclose(view(q + off), full(q), rtol=0, atol=1e-15)
    n_asked = len(asked)
    assert np.array_equal(lazy(q), full(q)) and len(asked) == n_asked


def test_lazy_grid_validation():
    with pytest.raises(ValueError, match="shape"):
        LazyGridSDF(np.zeros(3), 0.001, (4, 4), lambda i: (i, np.zeros(len(i))))
    with pytest.raises(ValueError, match="fill"):
        LazyGridSDF(np.zeros(3), 0.001, (4, 4, 4), None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="spacing"):
        LazyGridSDF(np.zeros(3), -1.0, (4, 4, 4), lambda i: (i, np.zeros(len(i))))
    lazy = LazyGridSDF(np.zeros(3), 0.001, (4, 4, 4), lambda i: (i[:0], np.zeros(0)))  # computes nothing
    with pytest.raises(RuntimeError, match="did not compute"):
        lazy(np.full((1, 3), 0.0015))


def test_lazy_grid_travels_by_pickle(seeded, rng):
    """A worker can be handed a grid: the copy has what was computed and computes the rest."""
    import pickle

    route = seeded.path_to(seeded.target("RB1").branch)
    g = seeded.sdf_grid(route, spacing=H)
    p = _queries(seeded, route, rng, 200)
    want = g(p)
    copy = pickle.loads(pickle.dumps(g))
    assert np.array_equal(copy(p), want)
    q = _queries(seeded, route, rng, 200)
    assert np.array_equal(copy(q), g(q))
