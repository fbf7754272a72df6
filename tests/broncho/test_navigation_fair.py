"""The fair accounting of the navigation trials: the same perception noise in every mode, the
misregistered roadmap for the controller and the route guide but the true airway for the camera
and the metrics, contact episodes and penetration depth from the trial's own clearances, the
tip-only ablation in the assisted pipeline, and the study's choice of modes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import cwbc.broncho.navigation.episode as episode
from cwbc.broncho.insertion import contact_episodes
from cwbc.broncho.navigation import MODES, NavigationConfig, navigate_target, study_runs, study_table, summarize
from cwbc.broncho.navigation.perception import Perception
from cwbc.robot import RobotSpec

from .conftest import FAST

SUMMARY_FIELDS = (
    "reached",
    "contact_episodes",
    "wall_contacts",
    "max_penetration_m",
    "min_clearance_m",
    "time_s",
    "path_length_m",
)


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_sees_the_same_noise_the_true_airway_and_navigates_by_the_roadmap(airway, mode, monkeypatch):
    seen: dict[str, list] = {"noise": [], "camera_airway": [], "guide_airway": []}
    observe, perception_init, guide = Perception.observe, Perception.__init__, episode.RouteGuide

    def spy_observe(self, *a, pixel_noise=None, **k):
        seen["noise"].append(None if pixel_noise is None else pixel_noise[1])
        return observe(self, *a, pixel_noise=pixel_noise, **k)

    def spy_init(self, air, *a, **k):
        seen["camera_airway"].append(air)
        perception_init(self, air, *a, **k)

    def spy_guide(air, *a, **k):
        seen["guide_airway"].append(air)
        return guide(air, *a, **k)

    monkeypatch.setattr(Perception, "observe", spy_observe)
    monkeypatch.setattr(Perception, "__init__", spy_init)
    monkeypatch.setattr(episode, "RouteGuide", spy_guide)
    cfg = NavigationConfig(**{**FAST, "time_limit": 1.0}, registration_error=2e-3)
    r = navigate_target(airway, RobotSpec.default(), "RB1", mode, config=cfg, seed=2)
    assert seen["noise"] and all(n == 2.0 for n in seen["noise"])  # the same 2 px in every mode
    assert seen["camera_airway"] == [airway]  # the camera renders the true airway
    road = seen["guide_airway"][0]
    assert road is not airway  # the route guide follows the misregistered roadmap
    reg = r.record["registration"]
    assert reg["tre_m"] == pytest.approx(2e-3, rel=1e-12)
    R, t = np.array(reg["rotation"]), np.array(reg["translation_m"])
    np.testing.assert_allclose(road.target("RB1").point, R @ airway.target("RB1").point + t, atol=1e-15)
    # the summary fields; the metrics are the true airway's, recounted from the trial's own log
    rec, log = r.record, r.log
    assert set(SUMMARY_FIELDS) <= set(rec)
    clear = airway.signed_distance(log["backbone"]) - RobotSpec.default().plant.rod_radius
    np.testing.assert_allclose(log["clearance"], clear.min(axis=1), atol=1e-12)
    assert rec["contact_episodes"] == contact_episodes(log["t"], log["clearance"], cfg.episode_gap)
    assert rec["max_penetration_m"] == max(0.0, -float(log["clearance"].min()))
    assert log["in_episode"].shape == log["t"].shape


def test_the_perception_noise_is_a_setting_of_the_trial(airway, monkeypatch):
    seen = []
    observe = Perception.observe

    def spy(self, *a, pixel_noise=None, **k):
        seen.append(pixel_noise)
        return observe(self, *a, pixel_noise=pixel_noise, **k)

    monkeypatch.setattr(Perception, "observe", spy)
    cfg = NavigationConfig(**{**FAST, "time_limit": 0.5}, perception_noise_px=0.0)
    navigate_target(airway, RobotSpec.default(), "RB1", "assisted", config=cfg, seed=2)
    assert seen and all(n is None for n in seen)
    with pytest.raises(ValueError, match="perception_noise_px"):
        NavigationConfig(perception_noise_px=-1.0)
    with pytest.raises(ValueError, match="episode_gap"):
        NavigationConfig(episode_gap=-1.0)
    with pytest.raises(ValueError, match="registration_error"):
        NavigationConfig(registration_error=float("nan"))


def test_the_tip_only_ablation_runs_the_assisted_pipeline_with_the_tip_mppi(airway, monkeypatch):
    made, shielded = [], []

    class Spy(episode.TipMPPI):
        def __init__(self, *a, **k):
            made.append(self)
            super().__init__(*a, **k)

    shield = episode._shield

    def spy_shield(*a, **k):
        shielded.append(1)
        return shield(*a, **k)

    monkeypatch.setattr(episode, "TipMPPI", Spy)
    monkeypatch.setattr(episode, "_shield", spy_shield)
    cfg = NavigationConfig(**{**FAST, "time_limit": 0.5})
    r = navigate_target(airway, RobotSpec.default(), "RB1", "assisted", config=cfg, seed=2)
    assert not made and shielded
    shielded.clear()
    t = navigate_target(airway, RobotSpec.default(), "RB1", "assisted-tip", config=cfg, seed=2)
    assert len(made) == 1 and shielded  # the tip-only MPPI, behind the same safety filter
    w = made[0].weights
    assert w.w_shape == 0.0 and w.w_obs == 0.0 and w.w_tip > 0
    assert not np.array_equal(t.log["q"], r.log["q"])  # the whole-body terms matter even here


def test_the_study_runs_the_modes_it_is_given():
    assert study_runs("joystick,assisted") == (
        ("joystick", "balanced"),
        ("assisted", "balanced"),
        ("assisted", "clearance"),
        ("assisted", "advance"),
    )
    assert study_runs(["assisted-tip", "joystick"]) == (("joystick", "balanced"), ("assisted-tip", "balanced"))
    with pytest.raises(ValueError, match="assisted-tip"):
        study_runs("assisted,tip")
    with pytest.raises(ValueError, match="modes"):
        study_runs("")


def test_the_study_table_carries_episodes_penetration_and_the_ablation():
    def rec(name, reached, episodes, contacts, pen):
        return {
            "name": name,
            "reached": reached,
            "contact_episodes": episodes,
            "wall_contacts": contacts,
            "max_penetration_m": pen,
            "min_clearance_m": -pen,
            "time_s": 40.0,
            "path_length_m": 0.3,
        }

    whole = [rec("a", True, 0, 0, 0.0), rec("b", True, 1, 4, 2e-4)]
    tip = [rec("a", True, 2, 9, 1e-3), rec("b", False, 3, 12, 1.2e-3)]
    t = summarize(tip)
    assert t["contact_episodes_mean"] == 2.5 and t["contact_episodes_total"] == 5
    assert t["max_penetration_m"] == 1.2e-3
    rows = [
        {
            "label": "assisted-balanced",
            "mode": "assisted",
            "task": "balanced",
            "totals": summarize(whole),
            "targets": whole,
        },
        {"label": "assisted-tip-balanced", "mode": "assisted-tip", "task": "balanced", "totals": t, "targets": tip},
    ]
    table = study_table(rows)
    assert "| assisted-tip-balanced | 2.5 +- 0.7 | 10.5 +- 2.1 | 1/2 | 40.0 +- 0.0 | -1.2 | 1.20 | - | - | - |" in table
    assert "| assisted-balanced | 0.5 +- 0.7 | 2.0 +- 2.8 | 2/2 |" in table and "2.3 +- 1.1" in table
    assert "reached 1 vs 2 of 2; contact episodes per trial 2.50 vs 0.50" in table


def test_cli_runs_the_ablation_with_a_registration_error(tmp_path):
    from cwbc_cli.main import cli

    out = tmp_path / "study"
    args = ["broncho", "study", "--targets", "RB1", "--time-limit", "0.3", "--samples", "8", "--quiet"]
    res = CliRunner().invoke(cli, args + ["--modes", "assisted-tip", "--registration-error", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "assisted-tip-balanced" / "summary.json").read_text())
    assert s["mode"] == "assisted-tip" and s["config"]["registration_error"] == pytest.approx(2e-3)
    assert s["targets"][0]["registration"]["tre_m"] == pytest.approx(2e-3, rel=1e-12)
    assert "| assisted-tip-balanced (2 mm registration error) |" in res.output
    res = CliRunner().invoke(cli, args + ["--modes", "tip", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "assisted-tip" in res.output


def test_cli_sets_the_joysticks_lost_time(tmp_path):
    from cwbc_cli.main import cli

    out = tmp_path / "nav"
    args = ["broncho", "navigate", "--mode", "joystick", "--targets", "RB1", "--time-limit", "0.3", "--no-gif"]
    res = CliRunner().invoke(cli, args + ["--quiet", "--joystick-lost-time", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["config"]["joystick"]["lost_time"] == 2.0
    res = CliRunner().invoke(cli, args + ["--joystick-lost-time", "-1", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "--joystick-lost-time" in res.output


def test_calibration_targets_are_the_trachea_main_and_lobar_bronchi_inside_their_lumen():
    """``--targets calibration``: a branch target lies on its branch's centreline, 3/4 of its
    length from its start (inside the lumen, short of the bifurcation); a target name wins over
    the branch of the same name."""
    from cwbc.broncho.airway import CALIBRATION_BRANCHES, make_airway
    from cwbc.broncho.navigation import resolve_targets

    airway = make_airway(None)
    names = resolve_targets(airway, "calibration")
    assert names == list(CALIBRATION_BRANCHES)
    for n in names:
        b, t = airway.branch(n), airway.target(n)
        assert t.branch == n
        seg = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        k = int(np.searchsorted(s, 0.75 * s[-1]))  # the centreline segment holding the point
        a, c = b.points[k - 1], b.points[k]
        along = np.dot(t.point - a, c - a) / np.dot(c - a, c - a)
        assert 0 <= along <= 1 and np.linalg.norm(a + along * (c - a) - t.point) < 1e-12
        assert np.isclose(s[k - 1] + along * seg[k - 1], 0.75 * s[-1])
        assert airway.signed_distance(t.point) > 0.5 * b.radius[-1]
    assert not np.allclose(airway.target("RB1").point, airway.branch_target("RB1").point)
    with pytest.raises(ValueError, match="unknown targets"):
        resolve_targets(airway, "RB1,nowhere")


def test_branch_targets_draw_their_own_random_streams():
    """Every calibration target gets its own streams (a shared index would make BI, RML and RLL,
    which share their route, one trial seen three times); the segmental targets keep theirs."""
    from cwbc.broncho.airway import CALIBRATION_BRANCHES
    from cwbc.broncho.navigation.study import TARGET_INDEX, target_index, trial_seeds

    seeds = {trial_seeds(0, n) for n in CALIBRATION_BRANCHES}
    assert len(seeds) == len(CALIBRATION_BRANCHES)
    assert target_index("RB1") == TARGET_INDEX["RB1"] and target_index("RMB") >= 1000
