"""The contact rod against known mechanics: a straight rod pushed into a curved tube that fits it
takes the tube's curvature, the wall's force acts along the wall normal and balances the base
reaction and the weight, the penetration stays small, and with the wall far away the rod is the
Cosserat plant's."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import simpson
from scipy.spatial.transform import Rotation

from cwbc.geometry import GridSDF, casadi_grid_sdf
from cwbc.plant import CosseratPlant
from cwbc.plant.contact import PENETRATION_TOLERANCE, ContactRod
from cwbc.plant.cosserat import integrate_rod, rod_terms

R_C = 0.1  # the tube's centreline radius (m)
GAP = 0.0005  # lumen radius - body radius (m)


def _with_plant(spec, **kw):
    return dataclasses.replace(spec, plant=dataclasses.replace(spec.plant, **kw))


def _torus(rho):
    """The lumen of a torus of centreline radius R_C through the origin, tangent to +z there,
    bending toward +x, lumen radius ``rho``: signed distance (positive inside) and its unit
    gradient."""

    def sdf(P):
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        return rho - np.sqrt((np.sqrt((x - R_C) ** 2 + z**2) - R_C) ** 2 + y**2)

    def normal(P):
        c = np.array([R_C, 0.0, 0.0])
        d = P - c
        radial = d * np.array([1.0, 0.0, 1.0])
        on_circle = c + R_C * radial / np.linalg.norm(radial, axis=-1, keepdims=True)
        out = P - on_circle
        return -out / np.linalg.norm(out, axis=-1, keepdims=True)

    return sdf, normal


def _casadi_torus(rho):
    """The same lumen as a CasADi function x -> (value, gradient): exact (a grid's spline cannot
    follow the distance's ridge on the centreline, 0.5 mm from a body in a 0.5 mm gap)."""
    x = ca.MX.sym("x", 3)
    ring = ca.sqrt((x[0] - R_C) ** 2 + x[2] ** 2)
    v = rho - ca.sqrt((ring - R_C) ** 2 + x[1] ** 2 + 1e-18)
    return ca.Function("torus", [x], [v, ca.gradient(v, x)])


@pytest.fixture(scope="module")
def tube():
    from cwbc.robot import RobotSpec

    spec = _with_plant(RobotSpec.default(), gravity=(0.0, 0.0, 0.0))
    rho = spec.plant.rod_radius + GAP
    sdf, normal = _torus(rho)
    field = _casadi_torus(rho)
    rod = ContactRod(spec, field)
    sol = rod.solve(spec.zero())  # cold: stiffness continuation
    return spec, sdf, normal, field, rod, sol


def _curvature(X):
    """Curvature of the circle through each three consecutive points (m-2,)."""
    a, b, c = X[:-2], X[1:-1], X[2:]
    cross = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return 2 * cross / (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1))


def test_straight_rod_in_a_curved_tube_takes_its_curvature(tube):
    spec, sdf, _, _, _, sol = tube
    X = sol.points_world
    s = np.arange(1, len(X) + 1) * spec.rest_length / len(X)
    kappa = _curvature(X)
    # the proximal 100 mm: the distal 50 mm relax toward the free tip, where m(L) = 0 forces
    # zero curvature (the rod's end presses on the outer wall instead of following it)
    # the 0.5 mm gap lets the curvature wander: a curve held within +-GAP of a circle over a
    # length l = 0.1 m may bend by up to ~ 16 GAP / l^2 = 0.8 1/m more or less (8 %)
    inside = s[1:-1] <= 0.1
    assert abs(kappa[inside].mean() * R_C - 1.0) < 0.05, kappa[inside]
    assert np.all(np.abs(kappa[inside] * R_C - 1.0) < 16 * GAP / 0.1**2 * R_C + 0.02), kappa[inside]
    # without the wall the unactuated, weightless rod is straight
    assert np.abs(X[-1, 0]) > 0.05
    # it stays in the lumen (checked on the exact torus, not the grid's spline)
    assert float((spec.plant.rod_radius - sdf(X)).max()) < 1e-3


def test_penetration_stays_below_the_tolerance(tube):
    spec, sdf, _, _, _, sol = tube
    exact = spec.plant.rod_radius - sdf(sol.points_world)
    assert np.abs(exact - sol.penetration).max() < 1e-12
    # along the body the distributed penalty keeps it under the tolerance; the free tip carries a
    # concentrated load (the whole tube's bending moment over a short lever) and goes deeper
    assert exact[:-1].max() < PENETRATION_TOLERANCE, exact
    assert exact[-1] < 3 * PENETRATION_TOLERANCE


def test_contact_force_acts_along_the_wall_normal(tube):
    _, _, normal, _, _, sol = tube
    _along_normal(sol, normal)


def test_on_a_grid_the_force_acts_along_the_wall_normal(spec):
    # the production path: the torus sampled on a 1.5 mm grid and evaluated by its spline, in a
    # 3 mm gap (the spline smooths the distance's ridge on the centreline over ~ 2 h)
    sp = _with_plant(spec, gravity=(0.0, 0.0, 0.0))
    sdf, normal = _torus(sp.plant.rod_radius + 0.003)
    grid = GridSDF.sample(sdf, [-0.015, -0.015, -0.015], [0.11, 0.015, 0.115], 0.0015)
    sol = ContactRod(sp, grid).solve(sp.zero())
    exact = sp.plant.rod_radius - sdf(sol.points_world)
    near = exact > -0.001  # where the wall is near (the points' distance to the ridge > 2 mm)
    assert near.sum() >= 5
    assert np.abs(exact - sol.penetration)[near].max() < 5e-5
    assert exact[:-1].max() < PENETRATION_TOLERANCE
    _along_normal(sol, normal)


def _along_normal(sol, normal):
    f = sol.contact_force
    mag = np.linalg.norm(f, axis=1)
    loaded = mag > 1.0  # N/m
    assert loaded.sum() >= 3
    cos = np.einsum("ij,ij->i", f[loaded] / mag[loaded, None], normal(sol.points_world[loaded]))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0


def test_force_balance_base_reaction_contact_and_weight(tube):
    spec0, _, _, field, _, _ = tube
    # gravity across the tube's plane and a tip force; one RK4 step per point so that the
    # backbone points are the integration nodes, and the contact force is integrated along the
    # solved shape by Simpson's rule, independently of the shooting
    spec = _with_plant(spec0, gravity=(0.0, -9.81, 0.0), tip_force=(0.0, 0.0, -0.05))
    rod = ContactRod(spec, field, steps_per_point=1)
    sol = rod.solve(spec.zero(), points_per_segment=40)
    ds = spec.rest_length / len(sol.points)
    f0 = rod.solve(spec.zero(), points_per_segment=40).contact_force  # same solve, warm
    assert np.allclose(f0, sol.contact_force)
    base_force = np.zeros((1, 3))  # the force at the clamped base: zero penetration there
    contact = simpson(np.concatenate([base_force, sol.contact_force]), dx=ds, axis=0)
    weight = spec.plant.density * spec.plant.area * spec.rest_length * np.asarray(spec.plant.gravity)
    reaction = -sol.n0  # the clamp on the rod (base frame = world here)
    balance = reaction + contact + weight + np.asarray(spec.plant.tip_force)
    total = simpson(np.linalg.norm(np.concatenate([base_force, sol.contact_force]), axis=1), dx=ds)
    assert total > 1.0  # N: the wall carries the rod
    assert np.linalg.norm(balance) < 0.02 * total, (balance, total)


def test_far_wall_reproduces_the_cosserat_plant(spec, rng):
    # a wide straight tube around a turned and shifted base: no point comes near its wall
    Rb = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    pb = np.array([0.01, -0.02, 0.03])
    axis = Rb[:, 2]

    def wide(P):
        d = P - pb
        return 0.3 - np.linalg.norm(d - np.einsum("...i,i->...", d, axis)[..., None] * axis, axis=-1)

    grid = GridSDF.sample(wide, pb - 0.2, pb + 0.2, 0.01)
    g_world = np.array([0.0, -9.81, 0.0])
    rod = ContactRod(spec, grid)
    rod.set_load(gravity=g_world)
    free = CosseratPlant(spec)
    free.set_load(gravity=Rb.T @ g_world)
    for _ in range(3):
        q = 0.5 * rng.uniform(spec.q_min, spec.q_max)
        sol = rod.solve(q, pb, Rb)
        ref = free.equilibrium(q)
        assert np.abs(sol.points - ref).max() < 1e-6
        assert np.allclose(sol.points_world, pb + ref @ Rb.T, atol=1e-6)
        assert sol.max_penetration < -0.1 and np.abs(sol.contact_force).max() < 1e-12


def test_compiled_steps_are_the_inline_rk4_of_the_documented_model(tube):
    # the shooting graph calls one compiled RK4 step per step (ContactRod._step_functions); the
    # reference here is the documented model built inline from the public pieces: rod_terms,
    # integrate_rod's own RK4 of rod_rhs, and f = rho A g + R_b^T k phi(r - sdf) grad sdf
    spec0, _, _, field, _, sol = tube
    spec = _with_plant(spec0, gravity=(0.0, -9.81, 0.0), tendon_coupling=0.3)
    rod = ContactRod(spec, field)
    pps = 5
    comp = rod._get(pps)
    q, g, F, M = ca.MX.sym("q", spec.nq), ca.MX.sym("g", 3), ca.MX.sym("F", 3), ca.MX.sym("M", 3)
    pb, Rf, k, z = ca.MX.sym("pb", 3), ca.MX.sym("R", 9), ca.MX.sym("k"), ca.MX.sym("z", 6)
    Rb = ca.reshape(Rf, 3, 3)
    terms = rod_terms(spec, q)
    r, w = spec.plant.rod_radius, rod.width

    def load(s, x):
        d, grad = field(pb + Rb @ x)
        pen = r - d
        phi = ca.fmax(pen, 0.0) + w * ca.log1p(ca.exp(-ca.fabs(pen) / w))  # w log(1 + exp(pen / w)), no overflow
        return terms.rho_A * g + Rb.T @ (k * phi * grad)

    L = terms.total_length
    state = (ca.MX.zeros(3, 1), ca.MX.eye(3), z[:3] * terms.EI / L, z[3:] * terms.EI)
    pts, (_p, _R, n, m) = integrate_rod(terms, pps, rod.steps_per_point, state, load)
    res = ca.vertcat((n - F) * L / terms.EI, (m - M) / terms.EI)
    P = ca.vertcat(q, g, F, M, pb, Rf, k)
    ref_res = ca.Function("ref", [z, P], [res])
    ref_jac = ca.Function("ref_jac", [z, P], [ca.jacobian(res, z)])
    ref_pts = ca.Function("ref_pts", [z, P], [ca.vec(ca.horzcat(*pts))])
    rng = np.random.default_rng(3)
    Rb0 = Rotation.from_rotvec([0.0, 0.02, 0.0]).as_matrix()  # turned into the tube's outer wall
    checked_contact = False
    for j in range(3):
        qj = spec.zero() + 0.02 * rng.uniform(spec.q_min, spec.q_max) * (j > 0)
        rod.solve(qj, np.zeros(3), Rb0, pps)  # an equilibrium against the wall, then a state near it
        zj = rod._z[pps] + 1e-6 * rng.standard_normal(6)
        Pj = rod._params(qj, Rb0, np.zeros(3), rod.stiffness)
        got = np.asarray(comp.residual(zj, Pj)).ravel()
        want = np.asarray(ref_res(zj, Pj)).ravel()
        assert np.all(np.isfinite(want)) and np.abs(want).max() > 1e-7  # off the equilibrium
        assert np.allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
        Jg, Jw = np.asarray(comp.jacobian(zj, Pj)), np.asarray(ref_jac(zj, Pj))
        assert np.allclose(Jg, Jw, rtol=1e-10, atol=1e-10 * np.abs(Jw).max())
        X, pen, _fc = comp.outputs(zj, Pj)
        assert np.allclose(np.asarray(X).ravel(), np.asarray(ref_pts(zj, Pj)).ravel(), rtol=0, atol=1e-13)
        checked_contact |= float(np.asarray(pen).max()) > 0.0
    assert checked_contact  # some of the states press into the wall


def test_grid_spline_matches_the_field_it_samples():
    c, R = np.array([0.01, 0.0, 0.02]), 0.008

    def ball(P):
        return R - np.linalg.norm(P - c, axis=-1)

    rng = np.random.default_rng(1)
    u = rng.normal(size=(100, 3))
    P = c + u / np.linalg.norm(u, axis=1)[:, None] * rng.uniform(0.004, 0.012, (100, 1))
    errs = []
    for h in (0.002, 0.001):
        F = casadi_grid_sdf(GridSDF.sample(ball, [-0.01, -0.02, 0.0], [0.03, 0.02, 0.04], h))
        errs.append(max(abs(float(F(p)[0]) - ball(p)) for p in P))
    # fourth order (the spline's prefilter): halving h divides the error by ~16
    assert np.log2(errs[0] / errs[1]) > 3.0
    assert errs[1] < 1e-6


def test_bad_input_is_refused(spec):
    grid = GridSDF.sample(lambda P: 0.05 - np.linalg.norm(P[..., :2], axis=-1), [-0.1] * 3, [0.1, 0.1, 0.2], 0.02)
    with pytest.raises(ValueError, match="stiffness"):
        ContactRod(spec, grid, stiffness=0.0)
    with pytest.raises(ValueError, match="width"):
        ContactRod(spec, grid, width=-1.0)
    with pytest.raises(ValueError, match="sdf must be"):
        ContactRod(spec, lambda p: p)  # type: ignore[arg-type]
    rod = ContactRod(spec, grid)
    with pytest.raises(ValueError, match="R_base"):
        rod.solve(spec.zero(), R_base=2 * np.eye(3))
    with pytest.raises(ValueError, match="p_base"):
        rod.solve(spec.zero(), p_base=(0.0, np.nan, 0.0))
