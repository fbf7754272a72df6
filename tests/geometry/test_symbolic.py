"""CasADi forms of the distances (the gradient MPC's constraints) against the numpy distances on
random points, SX and MX, one point or a (3, n) matrix of points."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from cwbc.geometry import (
    SQRT_EPS,
    Capsule,
    ObstacleSet,
    SDFObstacle,
    Sphere,
    casadi_capsule_distance,
    casadi_plane_distance,
    casadi_sphere_distance,
    segment_inv_length2,
)


def _eval(expr_fn, pts: np.ndarray, kind=ca.SX) -> np.ndarray:
    """Evaluate ``expr_fn(symbol (3, n))`` at ``pts (n, 3)`` -> array (rows, n)."""
    x = kind.sym("x", 3, pts.shape[0])
    f = ca.Function("f", [x], [expr_fn(x)])
    return np.array(f(pts.T))


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_sphere_and_capsule_match_numpy(rng, tol, kind):
    pts = rng.normal(size=(50, 3)) * 0.05
    s = Sphere([0.01, -0.02, 0.1], 0.008)
    caps = [Capsule([0.0, 0.0, 0.0], [0.02, 0.01, 0.12], 0.006), Capsule([0.01, 0.01, 0.05], [0.01, 0.01, 0.05], 0.004)]
    np.testing.assert_allclose(_eval(s.casadi_distance, pts, kind)[0], s.distance(pts), atol=tol["numpy_vs_casadi_m"])
    for c in caps:  # the second is degenerate (a sphere)
        np.testing.assert_allclose(
            _eval(c.casadi_distance, pts, kind)[0], c.distance(pts), atol=tol["numpy_vs_casadi_m"]
        )


def test_symbolic_obstacle_data(rng, tol):
    """Obstacle data as CasADi symbols (as the MPC passes them): one point at a time."""
    x, c, r = ca.SX.sym("x", 3), ca.SX.sym("c", 3), ca.SX.sym("r")
    a, b, il = ca.SX.sym("a", 3), ca.SX.sym("b", 3), ca.SX.sym("il")
    f = ca.Function(
        "f", [x, c, r, a, b, il], [casadi_sphere_distance(x, c, r), casadi_capsule_distance(x, a, b, il, r)]
    )
    for _ in range(20):
        p, cc, aa, bb = (rng.normal(size=3) * 0.05 for _ in range(4))
        rr = float(rng.uniform(0.0, 0.02))
        ds, dc = f(p, cc, rr, aa, bb, float(segment_inv_length2(aa, bb)))
        assert float(ds) == pytest.approx(float(Sphere(cc, rr).distance(p)), abs=tol["numpy_vs_casadi_m"])
        assert float(dc) == pytest.approx(float(Capsule(aa, bb, rr).distance(p)), abs=tol["numpy_vs_casadi_m"])


def test_set_casadi_distance_static_and_moving(rng, tol):
    T = 3
    obs = ObstacleSet(
        sphere_centers=rng.normal(size=(T, 2, 3)) * 0.05,
        sphere_radii=[0.01, 0.02],
        capsule_a=rng.normal(size=(T, 1, 3)) * 0.05,
        capsule_b=rng.normal(size=(T, 1, 3)) * 0.05,
        capsule_radii=0.005,
    )
    pts = rng.normal(size=(12, 3)) * 0.05
    for t in range(T):
        got = _eval(lambda x, t=t: obs.casadi_distance(x, step=t), pts)  # (3, n)
        np.testing.assert_allclose(got.T, obs.at(t).distances(pts), atol=tol["numpy_vs_casadi_m"])
    assert ObstacleSet.empty().casadi_distance(ca.SX.sym("x", 3, 4)).shape == (0, 4)
    np.testing.assert_array_equal(obs.capsule_inv_length2, segment_inv_length2(obs.capsule_a, obs.capsule_b))


def test_columns_are_built_alone():
    """A (3, n) input gives, per column, the expression of that column alone."""
    x = ca.SX.sym("x", 3, 2)
    both = casadi_sphere_distance(x, [0.0, 0.0, 0.1], 0.01)
    assert both.shape == (1, 2)
    assert str(both[0, 1]) == str(casadi_sphere_distance(x[:, 1], [0.0, 0.0, 0.1], 0.01))


def test_smoothed_root_keeps_the_gradient_finite_at_the_centre():
    x = ca.SX.sym("x", 3)
    d = casadi_sphere_distance(x, [0.0, 0.0, 0.1], 0.01)
    g = np.array(ca.Function("g", [x], [ca.jacobian(d, x)])([0.0, 0.0, 0.1]))
    assert np.all(np.isfinite(g))
    assert float(ca.Function("d", [x], [d])([0.0, 0.0, 0.1])) == pytest.approx(np.sqrt(SQRT_EPS) - 0.01, abs=1e-18)


def test_plane_distance_is_the_sdf_linearization(rng):
    s = Sphere([0.0, 0.0, 0.1], 0.01)
    p = rng.normal(size=(5, 3)) * 0.03 + [0.0, 0.0, 0.1]
    n, b = SDFObstacle(s.distance).linearize(p)
    for i in range(5):
        got = float(_eval(lambda x, i=i: casadi_plane_distance(x, n[i], b[i]), p[i : i + 1])[0, 0])
        assert got == pytest.approx(float(s.distance(p[i])), abs=1e-15)


def test_points_must_have_three_rows():
    with pytest.raises(ValueError, match="3 rows"):
        casadi_sphere_distance(ca.SX.sym("x", 2), [0.0, 0.0, 0.0], 0.01)
