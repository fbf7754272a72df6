"""Batch numpy kinematics against analytic solutions, and the RK4 ODE against the closed form."""

from __future__ import annotations

import numpy as np
import pytest

import cwbc
from cwbc.model.kinematics import closed_form, integrate_ode

from ..conftest import SPECS, TOL, make_spec, random_q


def planar_arc(l, k, s):
    """Point at arc length s of a planar arc of curvature k bending toward +x from the origin."""
    if k == 0:
        return np.array([0.0, 0.0, s])
    return np.array([2 * np.sin(0.5 * k * s) ** 2 / k, 0.0, np.sin(k * s) / k])  # no cancellation


def test_straight_robot_any_segments(any_spec):
    pts = cwbc.backbone(any_spec, any_spec.zero(), 4)
    m = 4 * any_spec.n_segments
    assert pts.shape == (m, 3)
    assert np.all(pts[:, :2] == 0.0)
    s = np.concatenate([[0.0], np.cumsum(any_spec.l0)])
    expected_z = np.concatenate([s[i] + any_spec.l0[i] * np.arange(1, 5) / 4 for i in range(any_spec.n_segments)])
    np.testing.assert_allclose(pts[:, 2], expected_z, atol=TOL["analytic_m"])
    assert cwbc.tip(any_spec, any_spec.zero())[2] == pytest.approx(any_spec.rest_length, abs=1e-15)


def test_extension_only(any_spec):
    q = np.zeros(any_spec.nq)
    q[0::3] = [0.3 * s.dl_limits[1] for s in any_spec.segments]
    tip = cwbc.tip(any_spec, q)
    np.testing.assert_allclose(tip, [0, 0, any_spec.lengths(q).sum()], atol=TOL["analytic_m"])


@pytest.mark.parametrize("c1", [1e-9, 1e-4, 0.005, 0.015, -0.012])
def test_planar_arc_one_segment(c1):
    spec = SPECS["one"]
    q = np.array([0.01, c1, 0.0])
    l = 0.09
    k = c1 / (l * spec.segments[0].d)
    pts = cwbc.backbone(spec, q, 7)
    s = l * np.arange(1, 8) / 7
    exp = np.stack([planar_arc(l, k, si) for si in s])
    np.testing.assert_allclose(pts, exp, atol=TOL["analytic_m"])


def test_bending_in_y_with_c2():
    spec = SPECS["one"]
    l = 0.08
    q = np.array([0.0, 0.0, 0.004])
    k = 0.004 / (l * spec.segments[0].d)
    tip = cwbc.tip(spec, q)
    exp = planar_arc(l, k, l)
    np.testing.assert_allclose(tip, [0.0, exp[0], exp[2]], atol=TOL["analytic_m"])


def test_quarter_circle():
    spec = SPECS["one"]
    d = spec.segments[0].d
    q = np.array([0.0, d * np.pi / 2, 0.0])  # bending angle c1 / d = 90 degrees
    l = 0.08
    pts, R = cwbc.backbone(spec, q, 2, frames=True)
    r = l / (np.pi / 2)
    np.testing.assert_allclose(pts[-1], [r, 0, r], atol=TOL["analytic_m"])
    np.testing.assert_allclose(pts[0], [r * (1 - np.cos(np.pi / 4)), 0, r * np.sin(np.pi / 4)], atol=TOL["analytic_m"])
    # tip tangent along +x, frame rotated 90 degrees about y
    np.testing.assert_allclose(R[-1], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


def test_two_segments_chain_analytically():
    # both segments bend by 45 degrees toward +x: together a quarter circle of twice the length
    spec = make_spec([0.05, 0.05])
    d = spec.segments[0].d
    q = np.array([0.0, d * np.pi / 4, 0.0, 0.0, d * np.pi / 4, 0.0])
    r = 0.1 / (np.pi / 2)
    np.testing.assert_allclose(cwbc.tip(spec, q), [r, 0, r], atol=TOL["analytic_m"])
    # opposite bends (S-curve): tip direction returns to +z, and it is symmetric
    q2 = np.array([0.0, d * np.pi / 4, 0.0, 0.0, -d * np.pi / 4, 0.0])
    pts, R = cwbc.backbone(spec, q2, 1, frames=True)
    np.testing.assert_allclose(R[-1], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(pts[-1], 2 * pts[0], atol=TOL["analytic_m"])


def test_bending_angle_is_independent_of_extension():
    spec = SPECS["one"]
    for dl in (-0.03, 0.0, 0.03):
        _, R = cwbc.backbone(spec, np.array([dl, 0.006, 0.0]), 1, frames=True)
        angle = np.arctan2(R[-1, 0, 2], R[-1, 2, 2])
        assert angle == pytest.approx(0.006 / spec.segments[0].d, abs=1e-12)


def test_frames_are_rotations_and_tangent_matches(any_spec, rng):
    q = random_q(any_spec, rng, (20,))
    pts, R = cwbc.backbone(any_spec, q, 50, frames=True)
    RtR = np.swapaxes(R, -1, -2) @ R
    assert np.abs(RtR - np.eye(3)).max() < TOL["rotation_orthonormal"]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # finite-difference tangent of the points matches the frames' z axis (mid-point rule)
    p_only = cwbc.backbone(any_spec, q, 50)
    np.testing.assert_allclose(p_only, pts, atol=1e-15)
    seg = slice(10, 12)
    chord = pts[:, 11] - pts[:, 10]
    chord /= np.linalg.norm(chord, axis=-1, keepdims=True)
    mid_t = 0.5 * (R[:, 10, :, 2] + R[:, 11, :, 2])
    mid_t /= np.linalg.norm(mid_t, axis=-1, keepdims=True)
    assert np.abs(chord - mid_t).max() < 1e-4, seg


def test_point_spacing_is_arc_length(any_spec, rng):
    q = random_q(any_spec, rng, (10,))
    pps = 400
    pts = cwbc.backbone(any_spec, q, pps)
    base = np.zeros((10, 1, 3))
    steps = np.linalg.norm(np.diff(np.concatenate([base, pts], axis=1), axis=1), axis=-1)
    total = steps.sum(axis=1)
    np.testing.assert_allclose(total, any_spec.lengths(q).sum(axis=-1), rtol=1e-5)


def test_batch_shapes_and_consistency(spec, rng):
    q = random_q(spec, rng, (3, 4))
    pts = cwbc.backbone(spec, q)
    assert pts.shape == (3, 4, 30, 3)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(pts[i, j], cwbc.backbone(spec, q[i, j]), atol=1e-15)
    assert cwbc.tip(spec, q).shape == (3, 4, 3)
    np.testing.assert_allclose(cwbc.tip(spec, q), pts[..., -1, :], atol=1e-15)
    assert cwbc.backbone(spec, np.zeros((0, 9))).shape == (0, 30, 3)


def test_ode_matches_closed_form_at_small_ds(any_spec, rng):
    q = random_q(any_spec, rng, (6,))
    cf, Rc = closed_form(any_spec, q, 5, frames=True)
    ode, Ro = integrate_ode(any_spec, q, 5, ds=1e-4, frames=True)
    assert np.abs(ode - cf).max() < TOL["ode_vs_closed_m"]
    assert np.abs(Ro - Rc).max() < 1e-7  # rotations are dimensionless; curvature up to 400 1/m here


def test_ode_batch_with_different_lengths_lands_on_each_end_point(spec, rng):
    # extensions over the whole range: every sample has its own length, the batch is stepped
    # to the longest one; each sample still ends exactly at its own tip
    q = random_q(spec, rng, (8,))
    q[:, 0::3] = np.linspace(spec.q_min[0], spec.q_max[0], 8)[:, None]
    ode = cwbc.backbone(spec, q, 10, method="ode", ds=1e-3)
    one_by_one = np.stack([cwbc.backbone(spec, qi, 10, method="ode", ds=1e-3) for qi in q])
    np.testing.assert_allclose(ode, one_by_one, atol=1e-15)
    cf = cwbc.backbone(spec, q, 10)
    assert np.abs(ode - cf).max() < 2e-7  # ds = 1 mm is already sub-micrometre


def test_rk4_convergence_order(spec):
    # one output point per segment so that the step, not the output grid, sets the error
    q = np.array([0.02, 0.012, -0.01, -0.02, -0.014, 0.008, 0.0, 0.01, 0.013])
    exact = cwbc.backbone(spec, q, 1)
    ds = np.array([8e-3, 4e-3, 2e-3, 1e-3, 5e-4])
    err = np.array([np.abs(cwbc.backbone(spec, q, 1, method="ode", ds=h) - exact).max() for h in ds])
    order = np.polyfit(np.log(ds), np.log(err), 1)[0]
    assert abs(order - 4.0) < TOL["rk4_order"], (order, err)


@pytest.mark.parametrize("bad", [0.0, -1e-3, np.nan, np.inf])
def test_bad_ds(spec, bad):
    with pytest.raises(ValueError, match="ds"):
        cwbc.backbone(spec, spec.zero(), method="ode", ds=bad)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "10"])
def test_bad_points_per_segment(spec, bad):
    with pytest.raises(ValueError, match="points_per_segment"):
        cwbc.backbone(spec, spec.zero(), bad)


def test_bad_method_and_q(spec):
    with pytest.raises(ValueError, match="method"):
        cwbc.backbone(spec, spec.zero(), method="euler")
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 9\)"):
        cwbc.backbone(spec, np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        cwbc.tip(spec, np.full(9, np.nan))


def test_out_of_limit_q_is_evaluated_not_clipped(spec):
    q = np.zeros(9)
    q[1] = 0.02  # beyond c_limits: evaluated as given
    k = 0.02 / (0.05 * 0.0075)
    tip1 = cwbc.backbone(spec, q, 1)[0]
    np.testing.assert_allclose(tip1, planar_arc(0.05, k, 0.05), atol=TOL["analytic_m"])
