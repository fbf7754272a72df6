"""The screened obstacle barrier of the linear rollout (``linear_min_distance``,
``LinearizedCost.obstacle_cost``) against the barrier written out as plain numpy on every
predicted point, for spheres (one radius and several), moving spheres, capsules and
signed-distance fields, with samples clear of, near and inside the obstacles; the point gains;
the trilinear grid against its formula and its normals against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

import cwbc
from cwbc.control import MPPI, CostWeights, LinearizedCost, MPPIConfig
from cwbc.control.screening import SCREEN_SLACK, linear_min_distance, point_gains
from cwbc.geometry import GridSDF, ObstacleSet, SDFObstacle

from ..conftest import random_q

PPS = 5
W = CostWeights()
THR = W.clearance + W.clearance_margin


def reference_barrier(U, x0, J, q0, dist, w=W):
    """Plain formula: every point of every step predicted, ``dist(X (k, T, m, 3)) -> (k, T, m)``
    its signed distance, the smallest over the points, the barrier summed over the horizon."""
    k, T, nq = U.shape
    m = x0.shape[0]
    X = x0[None, None] + ((U - q0) @ J.T).reshape(k, T, m, 3)
    dmin = dist(X).min(axis=-1)  # (k, T)
    v = (w.clearance + w.clearance_margin) - dmin
    return np.where(v > 0, w.w_obs * (1.0 + v / w.obstacle_ramp), 0.0).sum(axis=1), dmin


def sphere_dist(centers, radii):
    """Signed distance to spheres, centres (T, ks, 3) or (ks, 3), as a plain expression."""
    c = np.asarray(centers, dtype=float)
    r = np.asarray(radii, dtype=float)

    def dist(X):  # X (k, T, m, 3)
        cc = c[None, :, None, :, :] if c.ndim == 3 else c[None, None, None, :, :]
        return (np.sqrt(((X[..., None, :] - cc) ** 2).sum(axis=-1)) - r).min(axis=-1)

    return dist


def capsule_dist(a, b, r):
    """Signed distance to one static capsule a-b of radius r."""
    a, b = np.asarray(a, float), np.asarray(b, float)

    def dist(X):
        t = np.clip(((X - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        return np.linalg.norm(X - (a + t[..., None] * (b - a)), axis=-1) - r

    return dist


@pytest.fixture
def model(spec, rng):
    q0 = random_q(spec, rng) * 0.4
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    return q0, J, x0


def samples(rng, q0, K, T, scale=1.5e-3):
    """Two groups like MPPI's: around q0 with noise, and around a shifted centre with small
    constant offsets; one sample exactly at each centre."""
    nq = q0.size
    a = q0 + rng.normal(size=(K // 4, 1, nq)) * scale + rng.normal(size=(K // 4, T, nq)) * 0.2 * scale
    centre = q0 + rng.normal(size=(T, nq)) * scale
    b = centre + rng.normal(size=(K - K // 4, 1, nq)) * 0.1 * scale
    a[0], b[0] = q0, centre
    return np.ascontiguousarray(np.concatenate([a, b])), K // 4


def offsets_of(U, nw):
    """The second group of :func:`samples` as (centre, offsets)."""
    return U[nw], U[nw:, 0] - U[nw, 0]


def obstacle_cases(x0, T):
    m = x0.shape[0]
    mid, tip = x0[m // 2], x0[-1]
    drift = np.linspace(0.0, 0.006, T)[:, None, None] * np.array([1.0, -0.5, 0.0])
    moving_c = np.stack([mid + [0.024, 0.0, 0.0], tip + [0.0, 0.026, 0.0]])[None] + drift  # (T, 2, 3)
    inside_c = np.stack([tip + [0.004, 0.0, 0.0], x0[m // 3] + [0.0, 0.03, 0.0]])  # one swallows the tip
    cap_a, cap_b = mid + [0.025, 0.0, -0.01], mid + [0.025, 0.0, 0.01]
    return {
        "static spheres, two radii": (
            ObstacleSet(sphere_centers=inside_c, sphere_radii=[0.01, 0.002]),
            sphere_dist(inside_c, [0.01, 0.002]),
        ),
        "moving spheres, one radius": (
            ObstacleSet.moving_spheres(moving_c, [0.005, 0.005]),
            sphere_dist(moving_c, [0.005, 0.005]),
        ),
        "moving spheres, two radii": (
            ObstacleSet.moving_spheres(moving_c, [0.003, 0.006]),
            sphere_dist(moving_c, [0.003, 0.006]),
        ),
        "capsule and sphere": (
            ObstacleSet(
                sphere_centers=[tip + [0.0, -0.025, 0.0]],
                sphere_radii=[0.002],
                capsule_a=[cap_a],
                capsule_b=[cap_b],
                capsule_radii=[0.003],
            ),
            lambda X: np.minimum(
                sphere_dist([tip + [0.0, -0.025, 0.0]], [0.002])(X), capsule_dist(cap_a, cap_b, 0.003)(X)
            ),
        ),
    }


def test_screened_barrier_equals_the_plain_formula_for_obstacle_sets(spec, rng, model):
    q0, J, x0 = model
    K, T, nq = 400, 6, spec.nq
    m = x0.shape[0]
    U, nw = samples(rng, q0, K, T, scale=4e-3)  # tip spread ~ 2 cm: the screening has to choose
    cost = LinearizedCost(K, T, nq, m)
    inside = 0
    for name, (obs, dist) in obstacle_cases(x0, T).items():
        want, dmin = reference_barrier(U, x0, J, q0, dist)
        assert np.any(want == 0) and np.any(want > 0), f"{name}: the barrier must be exercised"
        inside += int(np.count_nonzero(dmin < 0))
        cost.update(J, x0, q0, np.broadcast_to(x0[-1], (T, 3)), W, obstacles=obs)
        for groups in ((), (nw,), (1, nw, K - 3)):
            got = cost.obstacle_cost(U, groups)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=f"{name}, groups {groups}")
            d = linear_min_distance(U, x0, J, q0, obs, THR, None, groups)  # (T, k)
            near = dmin.T <= THR + SCREEN_SLACK
            np.testing.assert_allclose(d[near], dmin.T[near], rtol=1e-12, atol=1e-15, err_msg=name)
            assert np.all(d[~near] > THR), f"{name}: a value above the threshold where nothing is near"
        # the second group given as offsets (not formed)
        got = cost.obstacle_cost(U[:nw], offsets=offsets_of(U, nw))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=f"{name}, offsets")
        got = cost.obstacle_cost(U[:0], offsets=offsets_of(U, nw))  # only offsets
        np.testing.assert_allclose(got, want[nw:], rtol=1e-12, atol=0, err_msg=f"{name}, offsets alone")
    assert inside > 0, "some points must lie inside an obstacle"


def test_screened_barrier_equals_the_plain_formula_for_fields(spec, rng, model):
    """A tube whose wall is near the body: the analytic field, the same on a grid (trilinear),
    a field given per horizon step (batch shape (T,), points passed horizon first), and the grid
    placed by a rigid pose per step (``frames``, looked up on the flat list of entries)."""
    q0, J, x0 = model
    K, T, nq = 300, 5, spec.nq
    m = x0.shape[0]
    U, nw = samples(rng, q0, K, T)
    axis = x0[m // 2, :2]  # the tube's axis, parallel to z; its wall's barrier band at the farthest point
    radius = float(np.hypot(*(x0[:, :2] - axis).T).max()) + THR + 0.001

    def tube(p):
        return radius - np.hypot(p[..., 0] - axis[0], p[..., 1] - axis[1])

    grid = GridSDF.sample(tube, x0.min(axis=0) - 0.05, x0.max(axis=0) + 0.05, 0.002)
    known = GridSDF.sample(tube, x0.min(axis=0) - 0.05, x0.max(axis=0) + 0.05, 0.002, source_lipschitz=1.0)
    shifts = np.linspace(0.0, 0.004, T)[:, None] * np.array([1.0, 0.0, 0.0])

    class PerStep(SDFObstacle):
        """The tube moved by ``shifts[t]`` at horizon step t."""

        def __init__(self):
            super().__init__(tube, name="moving tube")
            self.batch_shape = (T,)

        def _signed_distance(self, p):
            return tube(p - shifts.reshape((T,) + (1,) * (p.ndim - 2) + (3,)))

    # rigid poses per step (a rotation about the tube's axis direction and a shift), given as
    # ``frames``: the cost places the points in the field's frame itself
    ang = np.linspace(0.0, 0.3, T)
    Rs = np.stack([[[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]] for a in ang])
    Ps = np.stack([np.append(axis, 0.0) - Rs[t] @ np.append(axis, 0.0) for t in range(T)]) + shifts

    class Framed(SDFObstacle):
        """``grid(P_t + R_t x)`` at step t: the tube's grid turned about its axis and moved."""

        def __init__(self):
            super().__init__(grid, name="framed grid")
            self.batch_shape = (T,)
            self.frames = (Ps, Rs)

        def _signed_distance(self, p):
            return grid(np.einsum("tij,t...j->t...i", Rs, p) + Ps.reshape((T,) + (1,) * (p.ndim - 2) + (3,)))

    def framed(X):  # X (k, T, m, 3)
        return grid(np.einsum("tij,ktmj->ktmi", Rs, X) + Ps[None, :, None, :])

    cases = {
        "analytic": (SDFObstacle(tube), tube),
        "grid": (SDFObstacle(grid), grid),
        "per step": (PerStep(), lambda X: tube(X - shifts[None, :, None, :])),
        "grid in frames": (Framed(), framed),
        "grid of a known 1-Lipschitz field": (SDFObstacle(known), known),
    }
    cost = LinearizedCost(K, T, nq, m)
    for name, (obs, dist) in cases.items():
        want, dmin = reference_barrier(U, x0, J, q0, dist)
        assert np.any(want == 0) and np.any(want > 0), f"{name}: the barrier must be exercised"
        cost.update(J, x0, q0, np.broadcast_to(x0[-1], (T, 3)), W, obstacles=obs)
        for groups in ((), (nw,)):
            np.testing.assert_allclose(cost.obstacle_cost(U, groups), want, rtol=1e-12, atol=0, err_msg=name)
        got = cost.obstacle_cost(U[:nw], offsets=offsets_of(U, nw))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=f"{name}, offsets")


def test_few_near_rows_are_gathered_and_far_samples_skip_everything(spec, rng, model):
    """Most samples far from a small sphere and a few of them near it (the gathered-rows path),
    then every sample far (nothing evaluated: +inf)."""
    q0, J, x0 = model
    K, T, nq = 200, 4, spec.nq
    m = x0.shape[0]
    U = np.ascontiguousarray(np.broadcast_to(q0, (K, T, nq)) + rng.normal(size=(K, 1, nq)) * 1e-5)
    tip_dir = J[-3:].T @ np.array([1.0, 0.0, 0.0])
    U[:5] += 0.004 * tip_dir / np.linalg.norm(J[-3:] @ tip_dir)  # these move the tip ~4 mm along +x
    c = x0[-1] + [0.026, 0.0, 0.0]
    obs = ObstacleSet(sphere_centers=[c], sphere_radii=[0.002])
    want, dmin = reference_barrier(U, x0, J, q0, sphere_dist([c], [0.002]))
    assert np.count_nonzero(want) == 5
    d = linear_min_distance(U, x0, J, q0, obs, THR)
    np.testing.assert_allclose(d[:, :5], dmin[:5].T, rtol=1e-12)
    cost = LinearizedCost(K, T, nq, m)
    cost.update(J, x0, q0, np.broadcast_to(x0[-1], (T, 3)), W, obstacles=obs)
    np.testing.assert_allclose(cost.obstacle_cost(U), want, rtol=1e-12, atol=0)
    far = ObstacleSet(sphere_centers=[x0[-1] + [0.5, 0.0, 0.0]], sphere_radii=[0.01])
    assert np.all(np.isinf(linear_min_distance(U, x0, J, q0, far, THR)))


def test_mppi_samples_get_the_plain_barrier(spec):
    """On the samples of real MPPI steps beside two moving spheres (the guide group handed over
    as offsets), the barrier the controller adds equals the plain formula."""
    ctrl = MPPI(spec, MPPIConfig(samples=300, seed=3))
    T = ctrl.config.horizon
    cost = ctrl._cost
    seen = []
    plain = LinearizedCost.obstacle_cost

    def recording(self, U, groups=(), offsets=None):
        out = plain(self, U, groups, offsets)
        full = U if offsets is None else np.concatenate([U, offsets[0] + offsets[1][:, None, :]])
        seen.append((np.array(full), out.copy(), self.x0, self.J, self.q0))
        return out

    q = spec.zero()
    checked = 0
    for k in range(6):
        t = 0.05 * (k + 1 + np.arange(T))
        c = np.stack(
            [
                np.stack([0.028 + 0.0 * t, 0.01 * np.sin(t), 0.08 + 0.0 * t], -1),
                np.stack([-0.03 + 0.0 * t, 0.0 * t, 0.12 + 0.01 * t], -1),
            ],
            axis=1,
        )
        seen.clear()
        cost.obstacle_cost = recording.__get__(cost)
        try:
            q = ctrl.step(q, [0.03, 0.0, 0.13], obstacles=ObstacleSet.moving_spheres(c, [0.01, 0.008]))
        finally:
            del cost.obstacle_cost
        (U, got, x0, J, q0) = seen[0]
        assert U.shape[0] == 300
        want, _ = reference_barrier(U, x0, J, q0, sphere_dist(c, [0.01, 0.008]))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
        checked += int(np.count_nonzero(want))
    assert checked > 0, "some sample must be within the clearance"


def test_point_gains_bound_every_point_motion(spec, rng, model):
    """||J_i v|| <= g_i |v| for any v, with equality along J_i's top right singular vector."""
    _, J, _ = model
    g = point_gains(J)
    J3 = J.reshape(-1, 3, spec.nq)
    v = rng.normal(size=(500, spec.nq))
    moved = np.linalg.norm(np.einsum("mij,kj->kmi", J3, v), axis=-1)  # (500, m)
    assert np.all(moved <= g * np.linalg.norm(v, axis=1)[:, None] * (1 + 1e-12))
    for i in (0, len(g) // 2, len(g) - 1):
        top = np.linalg.svd(J3[i])[2][0]
        assert np.linalg.norm(J3[i] @ top) == pytest.approx(g[i], rel=1e-12)


def test_sdf_lipschitz_must_be_positive():
    assert SDFObstacle(lambda p: p[..., 0]).lipschitz == 1.0
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="lipschitz must be a finite number > 0"):
            SDFObstacle(lambda p: p[..., 0], lipschitz=bad)


def test_grid_lookup_is_the_trilinear_formula(rng):
    """Random node values: inside the box the value is the trilinear formula written corner by
    corner; outside, the value at the nearest box point minus the distance to the box."""
    values = rng.normal(size=(5, 6, 7))
    origin, h = np.array([0.1, -0.2, 0.3]), 0.01
    grid = GridSDF(origin, h, values)
    hi = origin + h * (np.array(values.shape) - 1)
    p = origin - 0.02 + (hi - origin + 0.04) * rng.random((2000, 3))
    p[:10] = origin + h * rng.integers(0, 5, size=(10, 3))  # on nodes
    p[10] = hi  # the far corner

    def trilinear(x):
        g = (x - origin) / h
        i = np.minimum(np.floor(g).astype(int), np.array(values.shape) - 2)
        f = g - i
        out = 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    wgt = (f[0] if dx else 1 - f[0]) * (f[1] if dy else 1 - f[1]) * (f[2] if dz else 1 - f[2])
                    out += wgt * values[i[0] + dx, i[1] + dy, i[2] + dz]
        return out

    want = np.array([trilinear(np.clip(x, origin, hi)) - np.linalg.norm(x - np.clip(x, origin, hi)) for x in p])
    np.testing.assert_allclose(grid(p), want, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(grid(p.reshape(40, 50, 3)), want.reshape(40, 50), rtol=1e-12, atol=1e-14)


def test_grid_normals_agree_with_finite_differences(rng):
    """The grid of a linear field reproduces it and its normal exactly; on the grid of a sphere's
    distance, the normal is the finite-difference gradient of the interpolant (step 1e-5 m,
    inside cells) and within the grid's accuracy of the sphere's normal."""
    n = np.array([0.3, -0.4, 0.866])
    n /= np.linalg.norm(n)
    lin = GridSDF.sample(lambda p: p @ n + 0.01, [-0.05] * 3, [0.05] * 3, 0.004)
    p = rng.uniform(-0.04, 0.04, size=(200, 3))
    np.testing.assert_allclose(lin(p), p @ n + 0.01, atol=1e-15)
    np.testing.assert_allclose(lin.normal(p), np.broadcast_to(n, p.shape), atol=1e-8)
    c, r = np.array([0.0, 0.01, 0.0]), 0.02
    grid = GridSDF.sample(lambda q: np.linalg.norm(q - c, axis=-1) - r, [-0.05] * 3, [0.05] * 3, 0.002)
    d = rng.normal(size=(300, 3))
    p = c + (r + rng.uniform(-0.005, 0.01, size=(300, 1))) * d / np.linalg.norm(d, axis=1, keepdims=True)
    h = 1e-5
    fd = np.stack([(grid(p + h * e) - grid(p - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
    fd /= np.linalg.norm(fd, axis=-1, keepdims=True)
    got = grid.normal(p)
    near_node = np.any(
        np.abs((p - grid.origin) / grid.spacing - np.round((p - grid.origin) / grid.spacing)) < 0.01, axis=1
    )
    np.testing.assert_allclose(got[~near_node], fd[~near_node], atol=1e-6)  # (kinks at cell faces aside)
    exact = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(got - exact, axis=1)) < 0.1  # first order in h / r = 0.1


def test_a_grid_wall_is_screened_with_its_own_lipschitz_bound():
    """The grid of the 1-Lipschitz field ``A + min(h, |p - o|)`` rises by h along all three edges
    from o, so its interpolant climbs the cell's diagonal at sqrt(3).  One point (J = I) sampled
    at o (value A, inside the barrier) and at o + 2 (e, e, e): the box centre o + (e, e, e) is
    3e above A, only sqrt(3) e from o.  With the bound 1 the screen would skip the sample at o
    (no barrier where there is one); with the grid's own bound it evaluates it."""
    h, e = 0.002, 0.0002
    A = THR - 0.5 * e
    o = np.array([0.01, -0.02, 0.1])
    values = np.full((3, 3, 3), A + h)
    values[0, 0, 0] = A
    grid = GridSDF(o, h, values)
    x0, J, q0 = o[None], np.eye(3), np.zeros(3)
    U = np.array([[[0.0, 0.0, 0.0]], [[2 * e, 2 * e, 2 * e]]])  # (k = 2, T = 1, nq = 3)
    exact = grid(o + U[:, 0])
    assert exact[0] == A < THR < exact[1]
    d = linear_min_distance(U, x0, J, q0, SDFObstacle(grid), THR)
    assert d[0, 0] == A  # evaluated: exact where the barrier acts
    assert d[0, 1] > THR
    unsafe = linear_min_distance(U, x0, J, q0, SDFObstacle(grid, lipschitz=1.0), THR)
    assert unsafe[0, 0] > THR  # what the 1-Lipschitz assumption gave: the barrier missed


def test_a_field_near_a_few_entries_only_gets_the_plain_barrier(spec, rng, model):
    """A ball given as a field (and its grid, static and placed by identity frames) beside one
    point, samples of graded noise: the bound flags most rows, but few (pair, row) entries, which
    are looked up on their flat list; the barrier equals the plain formula, and a field far from
    every sample costs nothing."""
    q0, J, x0 = model
    K, T, nq = 200, 4, spec.nq
    m = x0.shape[0]
    scale = 1e-3 * np.linspace(0.0, 1.0, K)[:, None, None] ** 4
    U = np.ascontiguousarray(np.broadcast_to(q0, (K, T, nq)) + rng.normal(size=(K, T, nq)) * scale)
    i = int(np.argmax(x0[:, 0]))  # the point the ball is beside
    c, radius = x0[i] + [THR + 0.004, 0.0, 0.0], 0.002

    def ball(p):
        return np.linalg.norm(p - c, axis=-1) - radius

    grid = GridSDF.sample(ball, x0.min(axis=0) - 0.03, x0.max(axis=0) + 0.03, 0.001)

    class Framed(SDFObstacle):
        """``fn`` placed by identity frames (its point-major call, or a grid's coordinate-major one)."""

        def __init__(self, fn):
            super().__init__(fn, name="framed")
            self.batch_shape = (T,)
            self.frames = (np.zeros((T, 3)), np.broadcast_to(np.eye(3), (T, 3, 3)))

        def _signed_distance(self, p):
            return self.fn(p)

    cost = LinearizedCost(K, T, nq, m)
    for name, (obs, dist) in {
        "ball": (SDFObstacle(ball), ball),
        "grid": (SDFObstacle(grid), grid),
        "framed ball": (Framed(ball), ball),
        "framed grid": (Framed(grid), grid),
    }.items():
        want, dmin = reference_barrier(U, x0, J, q0, dist)
        assert 0 < np.count_nonzero(want) < K, name
        cost.update(J, x0, q0, np.broadcast_to(x0[-1], (T, 3)), W, obstacles=obs)
        np.testing.assert_allclose(cost.obstacle_cost(U), want, rtol=1e-12, atol=0, err_msg=name)
        d = linear_min_distance(U, x0, J, q0, obs, THR)
        near = dmin.T <= THR + SCREEN_SLACK
        np.testing.assert_allclose(d[near], dmin.T[near], rtol=1e-12, err_msg=name)
    far = SDFObstacle(lambda p: 0.5 - p[..., 0])
    assert np.all(np.isinf(linear_min_distance(U, x0, J, q0, far, THR)))
