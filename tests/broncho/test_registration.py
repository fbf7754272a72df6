"""The misregistered CT roadmap: a rigid motion of the airway (its signed distance moves with it),
a target registration error that is exactly the one asked for, and a wall that differs from the
true one by about that much (never by more than the displacement: the distance is 1-Lipschitz)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cwbc.broncho.airway import Airway, Branch, misregister, registration_error
from cwbc.broncho.airway.registration import random_registration
from cwbc.broncho.navigation import NavigationConfig
from cwbc.broncho.navigation.episode import trial_roadmap
from cwbc.broncho.navigation.study import trial_seeds


def test_a_transformed_airway_carries_its_distance_field_along(airway):
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    t = np.array([0.004, -0.002, 0.001])
    moved = airway.transformed(R, t)
    assert [b.name for b in moved.branches] == [b.name for b in airway.branches]
    np.testing.assert_array_equal(moved.branch("LB4").radius, airway.branch("LB4").radius)
    np.testing.assert_allclose(moved.target("RB1").point, R @ airway.target("RB1").point + t, atol=1e-15)
    P = airway.centerline_points() + np.random.default_rng(1).normal(scale=0.004, size=(268, 3))
    np.testing.assert_allclose(moved.signed_distance(P @ R.T + t), airway.signed_distance(P), atol=1e-12)
    with pytest.raises(ValueError, match="proper rotation"):
        airway.transformed(np.diag([1.0, 1.0, -1.0]), t)  # a reflection
    with pytest.raises(ValueError, match="translation"):
        airway.transformed(R, [0.0, 1.0])


def test_the_drawn_transform_has_the_requested_registration_error(airway):
    for tre in (1e-4, 2e-3, 4e-3, 0.02):
        for seed in range(4):
            R, t, drawn = random_registration(airway, tre, np.random.default_rng(seed))
            # measured directly on the points, not through the module's own function
            P = airway.centerline_points()
            rms = np.sqrt(np.mean(np.sum((P @ R.T + t - P) ** 2, axis=1)))
            assert rms == pytest.approx(tre, rel=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
            assert drawn["angle_deg"] <= 60.0
    # a tiny tree (1 cm): 5 cm of error cannot all be rotation; the rest is translation
    tube = Airway((Branch("t", None, [[0, 0, 0], [0, 0, 0.01]], [0.002, 0.002]),), (), 1.0)
    R, t, drawn = random_registration(tube, 0.05, np.random.default_rng(0))
    assert registration_error(tube, R, t) == pytest.approx(0.05, rel=1e-12)
    # different seeds draw different transforms
    a, b = (misregister(airway, 2e-3, s)[1] for s in (0, 1))
    assert a["rotation"] != b["rotation"] and a["tre_m"] == pytest.approx(2e-3, rel=1e-12)
    with pytest.raises(ValueError, match="registration_error"):
        misregister(airway, -1e-3, 0)


def test_no_registration_error_leaves_the_roadmap_the_airway(airway):
    seeds = trial_seeds(0, "RB1")
    road, rec = trial_roadmap(airway, NavigationConfig(), seeds)
    assert road is airway  # the same object: the trial sees exactly what it saw before
    assert rec["tre_m"] == 0.0 and rec["rotation"] == np.eye(3).tolist() and rec["translation_m"] == [0.0] * 3


def test_the_controllers_wall_differs_from_the_true_wall_by_about_the_error(airway):
    """The controller's wall (the roadmap's sampled distance along the route, as the trial builds
    it) against the true airway's at the true centreline: pointwise within the displacement (the
    distance is 1-Lipschitz, plus the 1.5 mm grid's interpolation error), and in RMS a large part
    of the TRE (the displacement across the lumen shows; along it, it does not)."""
    tre = 2e-3
    route = airway.path_to(airway.target("LB4").branch)
    P = np.concatenate([airway.branch(n).points for n in route])
    cfg = NavigationConfig(registration_error=tre)
    for target in ("RB1", "LB4", "LB10"):
        road, rec = trial_roadmap(airway, cfg, trial_seeds(0, target))
        assert rec["tre_m"] == pytest.approx(tre, rel=1e-12) and road is not airway
        R, t = np.array(rec["rotation"]), np.array(rec["translation_m"])
        disp = np.linalg.norm(P @ R.T + t - P, axis=1)
        true = airway.signed_distance(P, branches=route)
        exact = road.signed_distance(P, branches=route) - true
        assert np.all(np.abs(exact) <= disp + 1e-12)
        assert 0.5 * tre < np.sqrt(np.mean(exact**2)) <= np.sqrt(np.mean(disp**2)) + 1e-12
        if target == "LB4":  # the grid costs ~10 s a route here: once
            grid = road.sdf_grid(route, spacing=cfg.wall_grid_spacing)
            seen = np.asarray(grid(P)) - true  # what the controller sees, against the truth
            assert np.all(np.abs(seen) <= disp + 1e-3)
            assert np.sqrt(np.mean(seen**2)) == pytest.approx(np.sqrt(np.mean(exact**2)), abs=3e-4)
    # the same (seed, target) draws the same roadmap (every mode, every copy); another target another
    r1, r2 = (trial_roadmap(airway, cfg, trial_seeds(0, n))[1] for n in ("RB1", "RB1"))
    assert r1 == r2
    assert trial_roadmap(airway, cfg, trial_seeds(0, "LB4"))[1] != r1
