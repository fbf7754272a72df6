"""Re-registration from the tip camera: the offset of a misregistered roadmap recovered from the
monocular depth of frames along a route (a known translation, and none), and in a trial."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.camera import MonocularDepth, PinholeCamera, camera_pose_from_tip, render_depth
from cwbc.broncho.figures import plot_reregistration
from cwbc.broncho.navigation import NavigationConfig, navigate_target
from cwbc.broncho.navigation.reregistration import CameraReregistration
from cwbc.robot import RobotSpec

from .conftest import FAST


def _frame(t: np.ndarray) -> np.ndarray:
    """A tip frame whose z axis is along ``t``."""
    t = t / np.linalg.norm(t)
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, t)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(t, x), t], axis=1)


def _estimate(airway, offset, route, seed):
    """The estimate after the frames of poses along ``route`` (3 mm off the centreline, the view
    tilted by up to ~10 degrees), the real depth through the default monocular model."""
    cam = PinholeCamera(width=64, height=64, fov_deg=100.0)
    mono = MonocularDepth()
    seq = mono.sequence(seed)
    rr = CameraReregistration(airway.transformed(np.eye(3), offset), cam, blur_px=mono.blur_sigma_px, memory=1e9)
    line0 = airway.route_centerline(route)
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line0, axis=0), axis=1))])
    s = np.arange(0.0, S[-1], 0.012)
    line = np.stack([np.interp(s, S, line0[:, j]) for j in range(3)], axis=1)
    rng = np.random.default_rng(seed)
    for k in range(2, len(line) - 1):
        p = line[k] + 0.003 * rng.uniform(-1, 1, 3) * np.array([1.0, 1.0, 0.0])
        if airway.signed_distance(p) < 0.001:
            continue
        tg = line[k + 1] - line[k - 1]
        R = _frame(tg / np.linalg.norm(tg) + 0.15 * rng.standard_normal(3))
        frame = render_depth(airway, cam, camera_pose_from_tip(p, R))
        rr.update(0.4 * k, p, R, seq.estimate(frame))
    return rr


@pytest.mark.parametrize("route", ["LB10", "RB1"])
def test_recovers_a_translated_roadmap(airway, route):
    """A roadmap moved 2 mm: the estimate after one route's frames is within 0.3 mm of the
    offset (the prior alone would leave all 2 mm), though the depth scale is unknown and noisy."""
    off = np.array([0.0012, -0.0012, 0.001])
    rr = _estimate(airway, off, route, seed=3)
    assert rr.frames >= 8
    assert np.linalg.norm(rr.offset - off) < 0.3e-3


def test_a_registered_roadmap_stays_put(airway):
    rr = _estimate(airway, np.zeros(3), "LB6", seed=4)
    assert rr.frames >= 8
    assert np.linalg.norm(rr.offset) < 0.3e-3


def test_a_trial_records_the_estimate_against_the_truth(airway, tmp_path):
    """A short assisted trial with a 2 mm misregistration and re-registration: the record holds
    the estimate, the true offset at the final tip and their distance, the log the estimate per
    step; without re-registration neither exists."""
    spec = RobotSpec.default()
    cfg = NavigationConfig(**{**FAST, "time_limit": 3.0}, registration_error=0.002, reregistration=True)
    r = navigate_target(airway, spec, "RB1", config=cfg)
    rec = r.record["reregistration"]
    true = np.asarray(rec["true_offset_m"])
    assert rec["frames"] >= 3
    assert rec["error_m"] == pytest.approx(np.linalg.norm(np.asarray(rec["offset_m"]) - true))
    assert rec["error_m"] < np.linalg.norm(true)  # better than believing the roadmap
    assert r.log["reregistration_offset"].shape == (len(r.log["t"]), 3)
    png = plot_reregistration([r], tmp_path / "reregistration.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plain = navigate_target(airway, spec, "RB1", config=NavigationConfig(**FAST, registration_error=0.002))
    assert "reregistration" not in plain.record and "reregistration_offset" not in plain.log


def test_validation(airway):
    with pytest.raises(ValueError, match="reregistration must be true or false"):
        NavigationConfig(reregistration="yes")
    with pytest.raises(ValueError, match="reregistration_memory"):
        NavigationConfig(reregistration_memory=0.0)
    with pytest.raises(ValueError, match="prior_sd"):
        CameraReregistration(airway, PinholeCamera(), prior_sd=-1.0)
