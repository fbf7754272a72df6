"""Metrics on known error sequences, clearance on analytic geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cwbc
from cwbc.metrics import (
    aggregate,
    settling_time,
    shape_errors,
    timing_metrics,
    tip_errors,
    tracking_metrics,
)
from cwbc.sim.obstacles import MovingSpheres, OscillatingSphere, dynamic_obstacles, sphere_clearance


def test_tracking_metrics_known_sequence():
    t = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    e = np.array([0.04, 0.03, 0.0, 0.002, 0.001, 0.003])
    m = tracking_metrics(t, e, settle_window=2.0)
    assert m["rmse"] == pytest.approx(math.sqrt((0.04**2 + 0.03**2 + 0.002**2 + 0.001**2 + 0.003**2) / 6), rel=1e-14)
    assert m["mean"] == pytest.approx(0.076 / 6, rel=1e-14)
    assert m["max"] == 0.04
    assert m["ss_mean"] == pytest.approx(0.002, rel=1e-14)  # samples at t = 2.0, 2.5, 3.0
    assert m["ss_max"] == 0.003


def test_tracking_metrics_window_after_run_gives_nan():
    m = tracking_metrics([0.1, 0.2], [1.0, 2.0], settle_window=5.0)
    assert math.isnan(m["ss_mean"]) and math.isnan(m["ss_max"])
    assert m["rmse"] == pytest.approx(math.sqrt(2.5))


def test_settling_time():
    t = np.arange(1, 7) * 0.1
    e = np.array([5.0, 3.0, 1.0, 2.0, 0.5, 0.5])
    assert settling_time(t, e, 1.5) == pytest.approx(0.5)  # last sample above is 2.0 at t = 0.4
    assert settling_time(t, e, 10.0) == pytest.approx(0.1)  # always below
    assert math.isnan(settling_time(t, e, 0.4))  # never settles
    assert settling_time(t, e, 2.0) == pytest.approx(0.3)  # "<=" threshold counts as settled


def test_tip_and_shape_errors():
    tip = np.array([[0.0, 0.0, 0.1], [0.003, 0.004, 0.1]])
    ref = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1]])
    np.testing.assert_allclose(tip_errors(tip, ref), [0.0, 0.005], atol=1e-16)
    spec = cwbc.RobotSpec.default()
    bb = cwbc.backbone(spec, spec.zero())
    shifted = np.stack([bb, bb + [0.0, 0.003, 0.004]])
    np.testing.assert_allclose(shape_errors(shifted, bb), [0.0, 0.005], atol=1e-15)
    np.testing.assert_allclose(shape_errors(shifted, np.stack([bb, bb])), [0.0, 0.005], atol=1e-15)


def test_timing_metrics():
    s = np.arange(1, 101) * 1e-3
    tm = timing_metrics(s)
    assert tm["median"] == pytest.approx(0.0505)
    assert tm["p95"] == pytest.approx(np.percentile(s, 95))


def test_aggregate_mean_std_and_nan_counts():
    recs = [{"a": 1.0, "s": 0.5, "name": "x"}, {"a": 3.0, "s": float("nan")}, {"a": 5.0, "s": 1.5}]
    agg = aggregate(recs)
    assert set(agg) == {"a", "s"}
    assert agg["a"]["mean"] == pytest.approx(3.0)
    assert agg["a"]["std"] == pytest.approx(math.sqrt(8 / 3))
    assert agg["s"] == {"mean": 1.0, "std": 0.5, "n": 2, "n_nan": 1}


@pytest.mark.parametrize(
    "fn, args",
    [
        (tracking_metrics, ([0.0, 1.0], [0.1])),
        (tracking_metrics, ([0.0], [float("nan")])),
        (settling_time, ([0.0, 1.0], [0.1, 0.2], -1.0)),
        (timing_metrics, ([],)),
        (tip_errors, (np.zeros((3, 3)), np.zeros((2, 3)))),
        (shape_errors, (np.zeros((3, 5, 3)), np.zeros((4, 3)))),
    ],
)
def test_metric_bad_input(fn, args):
    with pytest.raises(ValueError):
        fn(*args)


# ------------------------------------------------------------------------------ clearance
def test_sphere_clearance_analytic():
    pts = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]])  # (1, 2, 3)
    centers = np.array([[[0.05, 0.0, 0.1], [0.0, -0.2, 0.0]]])  # (1, 2, 3)
    radius = np.array([0.01, 0.05])
    np.testing.assert_allclose(sphere_clearance(pts, centers, radius), [0.04])
    np.testing.assert_allclose(sphere_clearance(pts, centers, radius, per_sphere=True), [[0.04, 0.15]])
    inside = sphere_clearance(np.array([[0.05, 0.0, 0.1]]), np.array([[0.05, 0.0, 0.1]]), np.array([0.01]))
    assert inside == pytest.approx(-0.01)


def test_dense_backbone_clearance_not_larger_than_sparse():
    """A sphere touching the body between two sparse points: dense sampling sees it."""
    spec = cwbc.RobotSpec.default()
    q = spec.zero()
    centers = np.array([[0.011, 0.0, 0.008]])  # between the sparse points at z = 0.005, 0.01 (pps=10)
    radius = np.array([0.01])
    sparse = sphere_clearance(cwbc.backbone(spec, q, 10), centers, radius)
    dense = sphere_clearance(cwbc.backbone(spec, q, 50), centers, radius)
    assert dense == pytest.approx(0.001, abs=1e-12)
    assert sparse > dense


def test_oscillating_sphere_motion_and_validation():
    s = OscillatingSphere(
        center=(0.0, 0.0, 0.1), direction=(0, 2, 0), amplitude=0.03, period=4.0, phase=0.0, radius=0.01
    )
    np.testing.assert_allclose(s.centers(1.0), [0.0, 0.03, 0.1], atol=1e-15)
    np.testing.assert_allclose(s.centers(np.array([0.0, 3.0])), [[0, 0, 0.1], [0, -0.03, 0.1]], atol=1e-15)
    with pytest.raises(ValueError, match="xy-plane"):
        OscillatingSphere(center=(0, 0, 0), direction=(0, 0, 1), amplitude=0.01, period=1.0, phase=0.0, radius=0.01)
    with pytest.raises(ValueError, match="period"):
        OscillatingSphere(center=(0, 0, 0), direction=(1, 0, 0), amplitude=0.01, period=0.0, phase=0.0, radius=0.01)


def test_dynamic_obstacles_two_spheres_at_different_heights():
    obs = dynamic_obstacles(np.random.default_rng(0))
    assert isinstance(obs, MovingSpheres) and obs.k == 2
    c = obs.centers(np.linspace(0, 10, 101))
    assert c.shape == (101, 2, 3)
    assert np.ptp(c[:, 0, 2]) == 0 and np.ptp(c[:, 1, 2]) == 0  # each stays at its height
    assert c[0, 0, 2] != c[0, 1, 2]
    assert np.ptp(c[:, 0, 1]) > 0.05  # they really move
    # the straight robot starts at least 0.025 m from both surfaces
    spec = cwbc.RobotSpec.default()
    assert sphere_clearance(cwbc.backbone(spec, spec.zero(), 50), c[0], obs.radius) >= 0.025 - 1e-12


def test_obstacle_set_conversion_matches_clearance():
    from cwbc.sim.obstacles import to_controller_obstacles

    obs = dynamic_obstacles(np.random.default_rng(1))
    c = obs.centers(np.arange(10) * 0.05)  # (T, k, 3)
    oset = to_controller_obstacles(c, obs.radius)
    assert oset.batch_shape == (10,)
    spec = cwbc.RobotSpec.default()
    bb = cwbc.backbone(spec, np.full(spec.nq, 0.004), 10)
    np.testing.assert_allclose(
        oset.min_distance(np.broadcast_to(bb, (10,) + bb.shape)),
        sphere_clearance(np.broadcast_to(bb, (10,) + bb.shape), c, obs.radius),
        atol=1e-14,
    )
