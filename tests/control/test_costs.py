"""The whole-body objective: brute-force evaluation, the linear-model quadratic form, its
minimizer against an independent least-squares formulation, weights validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cwbc
from cwbc.control import CostWeights, LinearizedCost, ObstacleSet, Sphere, horizon_cost, obstacle_penalty
from cwbc.control.costs import tip_nullspace_projector
from cwbc.control.validation import validate_shape_ref, validate_tip_ref

from ..conftest import random_q

PPS = 5


def brute_force_cost(spec, U, q_prev, tip_ref, w, shape_ref, obstacles, q_rest, P, model):
    """The module docstring's formula written out sample by sample, step by step.

    ``model(q) -> backbone (m, 3)``.  shape_ref None = backbone at q_prev.
    """
    K, T, _ = U.shape
    x_now = model(q_prev)
    m = x_now.shape[0]
    M = np.eye(3) if w.tip_metric is None else np.array(w.tip_metric)
    n_seg = spec.n_segments
    seg_scale = np.ones(n_seg) if w.segment_shape_scale is None else np.array(w.segment_shape_scale)
    out = np.zeros(K)
    for k in range(K):
        total = 0.0
        prev = q_prev
        for t in range(T):
            x = model(U[k, t])
            ref_shape = x_now if shape_ref is None else shape_ref[t]
            e = x[-1] - tip_ref[t]
            total += w.w_tip * e @ M @ e
            for i in range(m):  # point i belongs to segment i // (m / n_seg)
                total += w.w_shape / m * seg_scale[i // (m // n_seg)] * np.sum((x[i] - ref_shape[i]) ** 2)
            total += w.w_u * np.sum((U[k, t] - prev) ** 2)
            if shape_ref is None:  # a shape reference replaces the posture pull
                total += w.w_posture * np.sum((P @ (U[k, t] - q_rest)) ** 2)
            if obstacles is not None:
                dmin = min(obstacles.at(t).signed_distance(x).min(), np.inf)
                if dmin < w.clearance + w.clearance_margin:
                    total += w.w_obs * (1 + (w.clearance + w.clearance_margin - dmin) / w.obstacle_ramp)
            prev = U[k, t]
        e = model(U[k, -1])[-1] - tip_ref[-1]
        total += w.w_term * e @ M @ e
        out[k] = total
    return out


@pytest.fixture
def problem(spec, rng):
    K, T = 4, 3
    q0 = random_q(spec, rng) * 0.5
    U = np.clip(q0 + rng.normal(size=(K, T, spec.nq)) * 2e-3, spec.q_min, spec.q_max)
    tip_ref = cwbc.tip(spec, q0) + rng.normal(size=(T, 3)) * 0.01
    return q0, U, tip_ref


def test_default_weights_are_the_papers():
    w = CostWeights()
    assert (w.w_tip, w.w_shape, w.w_u, w.w_obs, w.clearance) == (100.0, 10.0, 10.0, 1e5, 0.02)


DIRECTIONAL = dict(
    tip_metric=(np.outer([0.6, 0.8, 0.0], [0.6, 0.8, 0.0]) * 3.0 + 0.2 * np.eye(3)).tolist(),
    segment_shape_scale=(0.0, 1.0, 4.0),
)


@pytest.mark.parametrize("with_shape", [False, True])
@pytest.mark.parametrize("shaping", [{}, DIRECTIONAL])
def test_nonlinear_cost_equals_brute_force(spec, rng, problem, with_shape, shaping):
    q0, U, tip_ref = problem
    K, T, _ = U.shape
    w = CostWeights(w_posture=0.7, **shaping)
    shape_ref = None
    if with_shape:
        shape_ref = cwbc.backbone(spec, random_q(spec, rng, (T,)) * 0.3, PPS)
    # a sphere close enough that some samples violate the clearance, moving over the horizon
    x_mid = cwbc.backbone(spec, q0, PPS)[PPS]
    centers = x_mid + np.array([0.021, 0.0, 0.0]) + np.arange(T)[:, None, None] * np.array([0.002, 0, 0])
    obs = ObstacleSet(sphere_centers=centers, sphere_radii=[0.003])
    q_rest = rng.uniform(-1e-3, 1e-3, spec.nq)
    P = tip_nullspace_projector(cwbc.jacobian(spec, q0, PPS)[-3:])
    X = cwbc.backbone(spec, U, PPS)
    terms: dict[str, np.ndarray] = {}
    S = horizon_cost(
        U,
        q0,
        X,
        tip_ref,
        w,
        shape_ref=shape_ref,
        current_backbone=cwbc.backbone(spec, q0, PPS),
        obstacles=obs,
        q_rest=q_rest,
        posture_projector=P,
        points_per_segment=PPS,
        terms=terms,
    )
    want = brute_force_cost(spec, U, q0, tip_ref, w, shape_ref, obs, q_rest, P, lambda q: cwbc.backbone(spec, q, PPS))
    np.testing.assert_allclose(S, want, rtol=1e-12, atol=1e-15)
    assert np.any(terms["obstacle"] > 0) and np.any(terms["obstacle"] == 0), "the test must exercise the barrier"
    np.testing.assert_allclose(sum(terms.values()), S, rtol=1e-14)


@pytest.mark.parametrize("shaping", [{}, DIRECTIONAL])
@pytest.mark.parametrize("shape_kind", ["none", "static", "per-step"])
def test_quadratic_form_equals_explicit_jacobian_rollout(spec, rng, shape_kind, shaping):
    K, T, nq = 50, 6, spec.nq
    m = spec.n_segments * PPS
    q0 = random_q(spec, rng) * 0.5
    q_prev = q0 + rng.normal(size=nq) * 1e-4
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    U = q0 + rng.normal(size=(K, T, nq)) * 2e-3
    tip_ref = x0[-1] + rng.normal(size=(T, 3)) * 0.01
    shape_ref = {
        "none": None,
        "static": x0 + rng.normal(size=(m, 3)) * 1e-3,
        "per-step": x0 + rng.normal(size=(T, m, 3)) * 1e-3,
    }[shape_kind]
    q_rest = rng.normal(size=nq) * 1e-3
    w = CostWeights(w_tip=120, w_shape=7, w_u=3, w_term=50, w_posture=2.0, **shaping)
    # explicit first-order rollout: x_t = x0 + J (q_t - q0), all points formed
    X = x0 + ((U - q0) @ J.T).reshape(K, T, m, 3)
    P = tip_nullspace_projector(J[-3:])
    want = horizon_cost(
        U,
        q_prev,
        X,
        tip_ref,
        w,
        shape_ref=shape_ref,
        current_backbone=x0,
        q_rest=q_rest,
        posture_projector=P,
        points_per_segment=PPS,
    )
    cost = LinearizedCost(K, T, nq, m)
    sref = validate_shape_ref(shape_ref, T, m)
    cost.update(J, x0, q0, tip_ref, w, shape_ref=sref, q_prev=q_prev, q_rest=q_rest)
    got = cost(np.ascontiguousarray(U))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    # and with obstacles, the barrier through the predicted backbones
    obs = ObstacleSet.from_shapes([Sphere(x0[m // 2] + [0.02, 0, 0], 0.002)])
    cost.update(J, x0, q0, tip_ref, w, shape_ref=sref, q_prev=q_prev, obstacles=obs, q_rest=q_rest)
    want_obs = horizon_cost(
        U,
        q_prev,
        X,
        tip_ref,
        w,
        shape_ref=shape_ref,
        current_backbone=x0,
        obstacles=obs,
        q_rest=q_rest,
        posture_projector=P,
        points_per_segment=PPS,
    )
    np.testing.assert_allclose(cost(np.ascontiguousarray(U)), want_obs, rtol=1e-9, atol=1e-12)
    assert np.any(want_obs - want > 0)


def test_minimizer_matches_independent_least_squares(spec, rng):
    """The quadratic's minimizer equals the solution of the stacked weighted least-squares
    problem built row by row from the objective's definition."""
    T, nq = 4, spec.nq
    m = spec.n_segments * PPS
    q0 = random_q(spec, rng) * 0.5
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    tip_ref = x0[-1] + rng.normal(size=(T, 3)) * 0.01
    q_rest = rng.normal(size=nq) * 1e-3
    w = CostWeights(w_tip=100, w_shape=10, w_u=10, w_term=100, w_posture=1.0)
    P = tip_nullspace_projector(J[-3:])
    np.testing.assert_allclose(J[-3:] @ P, 0.0, atol=1e-12)  # P spans the tip null space
    np.testing.assert_allclose(P @ P, P, atol=1e-12)
    cost = LinearizedCost(1, T, nq, m)
    cost.update(J, x0, q0, tip_ref, w, shape_ref=None, q_rest=q_rest)  # shape: stay (posture active)
    got = cost.minimizer(np.broadcast_to(q0, (T, nq)), mu=0.0)
    # rows: sqrt(weight) * (A U - b) for every term, U flattened (T nq)
    rows, rhs = [], []
    Jt = J[-3:]

    def block(t, A):
        R = np.zeros((A.shape[0], T * nq))
        R[:, t * nq : (t + 1) * nq] = A
        return R

    for t in range(T):
        rows.append(np.sqrt(w.w_tip) * block(t, Jt))
        rhs.append(np.sqrt(w.w_tip) * (tip_ref[t] - x0[-1] + Jt @ q0))
        rows.append(np.sqrt(w.w_shape / m) * block(t, J))
        rhs.append(np.sqrt(w.w_shape / m) * (J @ q0))  # x_ref = x0
        R = block(t, np.eye(nq)) - (block(t - 1, np.eye(nq)) if t > 0 else 0)
        rows.append(np.sqrt(w.w_u) * R)
        rhs.append(np.sqrt(w.w_u) * (q0 if t == 0 else np.zeros(nq)))
        rows.append(np.sqrt(w.w_posture) * block(t, P))
        rhs.append(np.sqrt(w.w_posture) * P @ q_rest)
    rows.append(np.sqrt(w.w_term) * block(T - 1, Jt))
    rhs.append(np.sqrt(w.w_term) * (tip_ref[-1] - x0[-1] + Jt @ q0))
    want = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(T, nq)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-12)
    # and it is a minimum of the evaluated cost
    cost3 = LinearizedCost(3, T, nq, m)
    cost3.update(J, x0, q0, tip_ref, w, q_rest=q_rest)
    cand = np.stack([got, got + 1e-5, got - rng.normal(size=(T, nq)) * 1e-5])
    S = cost3(cand)
    assert S[0] < S[1] and S[0] < S[2]


def test_box_minimizer_satisfies_kkt(spec, rng):
    """With bounds, the minimizer stays in the box and satisfies the optimality conditions of
    the box-constrained quadratic: zero gradient on free entries, outward gradient at bounds."""
    T, nq = 5, spec.nq
    m = spec.n_segments * PPS
    q0 = random_q(spec, rng) * 0.5
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    tip_ref = np.broadcast_to(x0[-1] + np.array([0.03, -0.02, -0.01]), (T, 3))  # far: the box binds
    cost = LinearizedCost(1, T, nq, m)
    cost.update(J, x0, q0, tip_ref, CostWeights())
    r = (np.arange(1, T + 1) * 1e-3)[:, None]
    lo, hi = np.clip(q0 - r, spec.q_min, spec.q_max), np.clip(q0 + r, spec.q_min, spec.q_max)
    x = cost.minimizer(np.broadcast_to(q0, (T, nq)), lo, hi, mu=0.0, iterations=20).ravel()
    assert np.all(x >= lo.ravel()) and np.all(x <= hi.ravel())
    g = 2 * cost.hessian() @ x + cost.lin
    at_lo, at_hi = x <= lo.ravel(), x >= hi.ravel()
    free = ~(at_lo | at_hi)
    assert at_lo.any() or at_hi.any(), "the test must exercise the bounds"
    scale = np.abs(g).max()
    assert np.all(np.abs(g[free]) <= 1e-6 * scale)
    assert np.all(g[at_lo] >= -1e-6 * scale) and np.all(g[at_hi] <= 1e-6 * scale)


def test_obstacle_penalty_shape():
    w = CostWeights(w_obs=1e5, clearance=0.02, clearance_margin=0.0, obstacle_ramp=0.01)
    d = np.array([0.05, 0.0201, 0.02, 0.0199, 0.01, -0.01])
    phi = obstacle_penalty(d, w)
    assert phi[0] == 0 and phi[1] == 0 and phi[2] == 0
    assert phi[3] > 1e5 and np.all(np.diff(phi[3:]) > 0)  # grows with the violation
    np.testing.assert_allclose(phi[4], 1e5 * (1 + 0.01 / 0.01))
    # the default safety margin moves the barrier out by 1 mm
    wm = CostWeights()
    assert wm.clearance_margin == 0.001
    phim = obstacle_penalty(np.array([0.0211, 0.0209, 0.02]), wm)
    assert phim[0] == 0 and phim[1] > 1e5
    np.testing.assert_allclose(phim[2], 1e5 * (1 + 0.001 / 0.01))


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"w_tip": -1}, "w_tip must be >= 0"),
        ({"w_shape": float("nan")}, "w_shape must be a finite number"),
        ({"w_u": "ten"}, "w_u must be a number"),
        ({"clearance": -0.01}, "clearance must be >= 0"),
        ({"obstacle_ramp": 0.0}, "obstacle_ramp must be > 0"),
        ({"w_posture": -0.5}, "w_posture must be >= 0"),
        ({"tip_metric": [[1, 0], [0, 1]]}, "finite 3 x 3 matrix"),
        ({"tip_metric": [[1, 1, 0], [0, 1, 0], [0, 0, 1]]}, "symmetric"),
        ({"tip_metric": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}, "positive semi-definite"),
        ({"segment_shape_scale": (1.0, -1.0)}, "finite and >= 0"),
        ({"segment_shape_scale": "abc"}, "finite and >= 0|sequence of numbers"),
    ],
)
def test_weights_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        CostWeights(**kw)


def test_weights_replace_and_dict_roundtrip():
    w = CostWeights().replace(w_tip=200.0, clearance=0.03)
    assert w.w_tip == 200.0 and w.clearance == 0.03 and w.w_shape == 10.0
    assert CostWeights.from_dict(w.to_dict()) == w
    shaped = CostWeights(**DIRECTIONAL)
    assert CostWeights.from_dict(shaped.to_dict()) == shaped
    with pytest.raises(ValueError, match="has 3 entries; the robot has 2 segments"):
        shaped.point_scale(2, 10)
    with pytest.raises(ValueError, match="unknown weight"):
        CostWeights().replace(w_tipp=1.0)
    with pytest.raises(ValueError, match="w_term must be >= 0"):
        CostWeights().replace(w_term=-1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        w.w_tip = 1.0  # type: ignore[misc]


def test_reference_validation():
    assert validate_tip_ref([0, 0, 0.1], 5).shape == (5, 3)
    with pytest.raises(ValueError, match=r"tip_ref must have shape \(5, 3\)"):
        validate_tip_ref(np.zeros((4, 3)), 5)
    with pytest.raises(ValueError, match="tip_ref contains NaN"):
        validate_tip_ref(np.full((5, 3), np.nan), 5)
    assert validate_shape_ref(np.zeros((6, 3)), 5, 6).shape == (5, 6, 3)
    with pytest.raises(ValueError, match=r"shape_ref must have shape \(6, 3\) or \(5, 6, 3\)"):
        validate_shape_ref(np.zeros((7, 3)), 5, 6)
    with pytest.raises(ValueError, match="shape_ref contains NaN"):
        validate_shape_ref(np.full((6, 3), np.inf), 5, 6)


def test_offset_costs_equal_full_evaluation(spec, rng):
    T, nq = 7, spec.nq
    m = spec.n_segments * PPS
    q0 = random_q(spec, rng) * 0.5
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    cost = LinearizedCost(20, T, nq, m)
    cost.update(J, x0, q0, x0[-1] + rng.normal(size=(T, 3)) * 0.01, CostWeights(w_posture=3.0), q_prev=q0 + 1e-4)
    center = q0 + rng.normal(size=(T, nq)) * 1e-3
    delta = rng.normal(size=(20, nq)) * 1e-3
    full = cost(np.ascontiguousarray(center + delta[:, None, :])).copy()
    np.testing.assert_allclose(cost.offset_costs(center, delta), full, rtol=1e-10)


def test_linear_obstacle_cost_with_moving_spheres_and_capsules(spec, rng):
    """The point filter and the expanded sphere distances of LinearizedCost against the direct
    evaluation on every predicted point (static and moving spheres, capsules)."""
    K, T, nq = 300, 5, spec.nq
    m = spec.n_segments * PPS
    q0 = random_q(spec, rng) * 0.5
    J = cwbc.jacobian(spec, q0, PPS)
    x0 = cwbc.backbone(spec, q0, PPS)
    # mostly a constant offset per sample (so that some samples stay clear over the whole horizon)
    U = q0 + rng.normal(size=(K, 1, nq)) * 1e-3 + rng.normal(size=(K, T, nq)) * 1e-5
    X = x0 + ((U - q0) @ J.T).reshape(K, T, m, 3)
    tip_ref = np.broadcast_to(x0[-1], (T, 3))
    w = CostWeights()
    drift = np.linspace(0, 0.004, T)[:, None, None] * np.array([1.0, 0.0, 0.0])
    sets = {
        "static spheres": ObstacleSet.from_shapes(
            [Sphere(x0[m // 2] + [0.021, 0, 0], 0.002), Sphere([0.5, 0.5, 0.5], 0.01)]
        ),
        "moving spheres": ObstacleSet.moving_spheres(
            np.stack([x0[m // 3] + [0.0, 0.03, 0], x0[-1] + [0.02, 0.0, 0.0]])[None] + drift, [0.001, 0.0]
        ),
        "moving capsule + sphere": ObstacleSet(
            sphere_centers=(x0[-1] + [0.0, -0.02, 0.0])[None, None] + drift,
            sphere_radii=[0.0],
            capsule_a=(x0[m // 2] + [0.02, 0.0, 0.0])[None, None] + drift,
            capsule_b=(x0[m // 2] + [0.02, 0.0, 0.0])[None, None] + drift + [0, 0, 0.01],
            capsule_radii=[0.0],
        ),
    }
    cost = LinearizedCost(K, T, nq, m)
    for name, obs in sets.items():
        cost.update(J, x0, q0, tip_ref, w, obstacles=obs)
        got = cost.obstacle_cost(np.ascontiguousarray(U))
        want = obstacle_penalty(obs.signed_distance(X).min(axis=-1), w).sum(axis=-1)
        assert np.any(want > 0) and np.any(want == 0), f"{name}: the barrier must be exercised"
        np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=name)
        idx = cost.candidate_points(U.min(axis=0), U.max(axis=0))
        assert idx.size < m, f"{name}: the point filter should drop far points"
