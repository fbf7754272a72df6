"""Navigation trials end to end: short trials with their records, logs and result files, the
totals and the study table, the command line (against geometry and invariants, not against
recorded numbers)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from cwbc.broncho.navigation import (
    NavigationConfig,
    navigate_target,
    paired,
    resolve_targets,
    run_navigation,
    study_from_dirs,
    study_table,
    summarize,
    with_extension_limit,
)
from cwbc.broncho.navigation.study import _setup
from cwbc.control import CostWeights
from cwbc.model import backbone
from cwbc.robot import RobotSpec

from ..conftest import make_spec
from .conftest import FAST


def test_targets_are_resolved_and_checked(airway):
    assert len(resolve_targets(airway, "all")) == 18
    assert resolve_targets(airway, "RB1, LB6") == ["RB1", "LB6"]
    with pytest.raises(ValueError, match="unknown targets"):
        resolve_targets(airway, "RB11")


@pytest.mark.parametrize("mode", ["assisted", "joystick"])
def test_short_trial_records_and_logs_are_consistent(airway, mode):
    spec = RobotSpec.default()
    cfg = NavigationConfig(**FAST)
    r = navigate_target(airway, spec, "RB1", mode, config=cfg, seed=3)
    rec, log = r.record, r.log
    assert set(rec) >= {"name", "reached", "wall_contacts", "time_s", "path_length_m", "min_clearance_m"}
    N = len(log["t"])
    assert N == int(round(cfg.time_limit / cfg.dt)) + 1 and not rec["reached"]
    assert log["q"].shape == (N, spec.nq) and log["base"].shape == (N, 4, 4)
    assert log["backbone"].shape == (N, spec.n_segments * cfg.contact_points_per_segment, 3)
    assert np.all(spec.within_limits(log["q"]))
    # the insertion made is at most the insertion asked for, in the same direction
    assert log["speed"].shape == log["speed_request"].shape == (N,)
    assert np.all(np.abs(log["speed"]) <= np.abs(log["speed_request"]) + 1e-12)
    assert np.all(log["speed"] * log["speed_request"] >= 0.0)
    assert np.any(log["speed_request"] != 0.0)
    # what the safety filter passed lies between the request and what the stage made, and the
    # stage never advances the base farther than the trail's lead allowed
    assert log["speed_filtered"].shape == log["lead_room"].shape == log["mppi_cost"].shape == (N,)
    assert np.all(np.abs(log["speed"]) <= np.abs(log["speed_filtered"]) + 1e-12)
    assert np.all(np.abs(log["speed_filtered"]) <= np.abs(log["speed_request"]) + 1e-12)
    assert np.all(log["speed_filtered"] * log["speed_request"] >= 0.0)
    assert np.all(log["lead_room"] >= 0.0)
    assert np.all(log["speed"] * cfg.dt <= log["lead_room"] + 1e-12)
    if mode == "assisted":  # the MPPI's smallest sampled cost, every step but the last
        assert np.all(np.isfinite(log["mppi_cost"][:-1])) and np.all(log["mppi_cost"][:-1] >= 0.0)
    else:
        assert np.all(np.isnan(log["mppi_cost"]))
    # the recorded metrics are the ones of the recorded body, against the whole tree
    clear = airway.signed_distance(log["backbone"]) - spec.plant.rod_radius
    np.testing.assert_allclose(log["clearance"], clear.min(axis=1), atol=1e-12)
    assert rec["min_clearance_m"] == pytest.approx(float(clear.min()), abs=1e-12)
    tip = log["backbone"][:, -1]
    assert rec["path_length_m"] == pytest.approx(float(np.linalg.norm(np.diff(tip, axis=0), axis=1).sum()), rel=1e-9)
    # the base moves along the trail: rotations stay orthonormal, the base only advances in the trachea here
    R = log["base"][:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # the same seed reproduces the trial exactly
    r2 = navigate_target(airway, spec, "RB1", mode, config=cfg, seed=3)
    np.testing.assert_array_equal(r2.log["q"], log["q"])


def test_a_following_barrier_ranks_the_samples_where_the_fixed_one_bars_them_all(airway):
    """A barrier that keeps more room than the trachea has (clearance_extra 40 mm) bars every MPPI
    sample of every step (the smallest sampled cost is at least w_obs): the step only minimizes
    the violation.  The same barrier following the body (barrier_follow 2 mm: its clearance the
    room the body has less 2 mm) lets samples through in every step, and the body keeps the
    safety filter's margin either way."""
    spec = RobotSpec.default()
    w_obs = CostWeights().w_obs
    costs = {}
    for follow in (None, 0.002):
        cfg = NavigationConfig(**FAST, clearance_extra=0.04, barrier_follow=follow)
        r = navigate_target(airway, spec, "RB1", "assisted", config=cfg, seed=3)
        costs[follow] = r.log["mppi_cost"][:-1]
        assert r.record["min_clearance_m"] > cfg.shield_margin
    assert np.all(costs[None] >= w_obs)
    assert np.all(costs[0.002] < w_obs)


def test_run_navigation_writes_the_result_files(airway, tmp_path):
    spec = RobotSpec.default()
    out = tmp_path / "study" / "joystick"
    calls = []
    s = run_navigation(
        airway,
        spec,
        out,
        mode="joystick",
        targets="RB1,LB6",
        seed=1,
        config=NavigationConfig(**FAST),
        gif=False,
        progress=lambda *a: calls.append(a),
    )
    data = json.loads((out / "summary.json").read_text())
    assert data == json.loads(json.dumps(s))
    assert json.loads((out / "provenance.json").read_text()) == data["provenance"]
    assert calls[0] == (0, 2, "navigate joystick") and [c[0] for c in calls] == [0, 1, 2]
    assert calls[-1][3].startswith("LB6: ")  # the finished target, reached or not, contacts, time
    assert [t["name"] for t in data["targets"]] == ["RB1", "LB6"]
    for t in data["targets"]:
        for k in ("name", "reached", "wall_contacts", "time_s", "path_length_m", "min_clearance_m"):
            assert k in t
        with np.load(out / f"{t['name']}.npz") as z:
            assert {"t", "q", "base", "backbone", "body_radius"} <= set(z.files)
            assert float(z["body_radius"]) == spec.plant.rod_radius
    assert (out / "phantom.json").exists() and (out / "paths.png").stat().st_size > 0
    assert (out / "camera_frames.png").exists()
    assert not list(out.glob("*.tmp*"))
    assert data["totals"]["n_targets"] == 2
    # the study table is rebuilt from the run folders it finds
    study = study_from_dirs(tmp_path / "study")
    assert [r["label"] for r in study["runs"]] == ["joystick"]
    assert (tmp_path / "study" / "study.md").read_text() == study["table"]
    (out / "summary.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        study_from_dirs(tmp_path / "study")
    with pytest.raises(ValueError, match="joystick"):
        run_navigation(airway, spec, None, mode="joystick", task="clearance", targets="RB1")


def test_run_figures_name_the_set_up(airway, tmp_path, monkeypatch):
    """paths.png and camera_frames.png of a run off the default set-up name it in their titles
    (a randomized phantom's seed here), like study.md and modes.png."""
    import cwbc.broncho.figures as figs

    titles = {}
    monkeypatch.setattr(figs, "plot_navigation_paths", lambda a, r, path, title="": titles.setdefault("paths", title))
    monkeypatch.setattr(figs, "plot_camera_frames", lambda f, path, title="": titles.setdefault("frames", title))
    cfg = NavigationConfig(**{**FAST, "time_limit": 0.2})
    run_navigation(
        airway,
        RobotSpec.default(),
        tmp_path / "a",
        targets="RB1",
        config=cfg,
        gif=False,
        phantom_info={"seed": 3, "scale": airway.scale},
    )
    assert titles["paths"] == "assisted/balanced (phantom seed 3): tip paths"
    assert titles["frames"] == "assisted/balanced (phantom seed 3), RB1: camera frames"
    titles.clear()
    run_navigation(airway, RobotSpec.default(), tmp_path / "b", targets="RB1", config=cfg, gif=False)
    assert titles["paths"] == "assisted/balanced: tip paths"


def test_summary_and_table():
    recs = [
        {
            "name": "a",
            "reached": True,
            "wall_contacts": 1,
            "time_s": 50.0,
            "path_length_m": 0.5,
            "min_clearance_m": -0.001,
        },
        {
            "name": "b",
            "reached": False,
            "wall_contacts": 3,
            "time_s": 120.0,
            "path_length_m": 0.4,
            "min_clearance_m": 0.002,
        },
    ]
    t = summarize(recs)
    assert t["reached"] == 1 and t["wall_contacts_mean"] == 2.0
    assert t["wall_contacts_std"] == pytest.approx(math.sqrt(2.0))
    assert t["time_s_mean_reached"] == 50.0 and t["min_clearance_m"] == -0.001
    rows = [
        {"label": "joystick", "mode": "joystick", "task": None, "totals": t},
        {"label": "assisted-balanced", "mode": "assisted", "task": "balanced", "totals": t},
    ]
    table = study_table(rows)
    # records without contact episodes and penetration (older summaries) give "-" for them
    assert "| joystick | - | 2.0 +- 1.4 | 1/2 | 50.0 +- 0.0 | -1.0 | - |" in table and "7.4 +- 2.0" in table
    # a run off the default set-up says so after its label
    assert _setup("assisted", NavigationConfig().to_dict()) == "" and _setup("joystick", None) == ""
    off = NavigationConfig(plant="cosserat", shape_feedback=False, shield_margin=None).to_dict()
    assert _setup("assisted", off) == "cosserat plant, no shape feedback, no safety filter"
    assert _setup("joystick", off) == "cosserat plant"
    assert _setup("assisted", None, None, {"seed": None, "nominal": True}) == ""  # the nominal tree
    assert _setup("joystick", off, None, {"seed": 3, "nominal": False}) == "phantom seed 3, cosserat plant"
    assert _setup("assisted", None, None, {"file": "/data/patient7/phantom.json"}) == "phantom from phantom.json"
    rows[1]["setup"] = _setup("assisted", NavigationConfig(plant="cosserat").to_dict())
    assert "| assisted-balanced (cosserat plant) | - | 2.0 +- 1.4 |" in study_table(rows)
    reg = NavigationConfig(registration_error=2e-3).to_dict()
    assert _setup("assisted", reg) == "2 mm registration error" and _setup("joystick", reg) == "2 mm registration error"


def test_paired_comparison_uses_only_targets_both_modes_reached():
    def rec(name, reached, t, c):
        return {
            "name": name,
            "reached": reached,
            "wall_contacts": 0,
            "time_s": t,
            "path_length_m": 0.1,
            "min_clearance_m": c,
        }

    fast = [rec("a", True, 20.0, 0.001), rec("b", True, 30.0, 0.001), rec("c", False, 100.0, 0.0)]
    slow = [rec("a", True, 40.0, 0.002), rec("b", True, 60.0, 0.002), rec("c", True, 90.0, 0.002)]
    p = paired(fast, slow)
    assert p["both_reached"] == 2 and p["n_common"] == 3
    assert p["time_change"] == pytest.approx(50.0 / 100.0 - 1.0)  # c is left out: only slow reached it
    assert p["mean_min_clearance_m"] == pytest.approx((2.0 / 3.0 * 1e-3, 2e-3))
    assert paired(fast, [rec("z", True, 1.0, 0.0)])["time_change"] is None
    t = summarize(slow)
    rows = [
        {"label": "assisted-balanced", "mode": "assisted", "task": "balanced", "totals": t, "targets": slow},
        {
            "label": "assisted-advance",
            "mode": "assisted",
            "task": "advance",
            "totals": summarize(fast),
            "targets": fast,
        },
    ]
    assert "advance vs balanced, target by target: time -50 % on the 2 targets both reached" in study_table(rows)


def test_cli_help_states_the_configs_defaults():
    from cwbc_cli.main import cli

    out = CliRunner().invoke(cli, ["broncho", "navigate", "--help"]).output
    cfg = NavigationConfig()
    assert f"(default {cfg.samples})" in out and f"(default {cfg.time_limit:g})" in out


def test_cli_navigate_rejects_bad_targets_and_joystick_tasks(tmp_path):
    from cwbc_cli.main import cli

    runner = CliRunner()
    res = runner.invoke(cli, ["broncho", "navigate", "--targets", "XX9", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "unknown targets" in res.output
    res = runner.invoke(
        cli, ["broncho", "navigate", "--mode", "joystick", "--task", "advance", "--out", str(tmp_path / "y")]
    )
    assert res.exit_code != 0 and "joystick" in res.output
    res = runner.invoke(cli, ["broncho", "navigate", "--help"])
    assert res.exit_code == 0 and "--task" in res.output and "summary.json" in res.output


def test_cli_navigate_passes_the_plant_and_the_ablations_to_the_trial(tmp_path):
    from cwbc_cli.main import cli

    out = tmp_path / "cos"
    res = CliRunner().invoke(
        cli,
        [
            "broncho",
            "navigate",
            "--targets",
            "RB1",
            "--time-limit",
            "0.3",
            "--samples",
            "8",
            "--plant",
            "cosserat",
            "--no-shape-feedback",
            "--no-safety-filter",
            "--barrier-follow",
            "0.3",
            "--no-gif",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "reached 0/1" in res.output and "time - (none reached)" in res.output and "nan" not in res.output
    cfg = json.loads((out / "summary.json").read_text())["config"]
    assert cfg["plant"] == "cosserat" and cfg["shape_feedback"] is False and cfg["shield_margin"] is None
    assert cfg["gravity"] == [0.0, -9.81, 0.0]
    assert cfg["barrier_follow"] == pytest.approx(3e-4, rel=1e-12)
    res = CliRunner().invoke(cli, ["broncho", "navigate", "--plant", "rigid", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "nominal" in res.output and "cosserat" in res.output


def test_cli_navigate_plans_with_a_learned_model_and_says_so(tmp_path):
    """An untrained hybrid model (zero residual: the kinematic ODE in torch) drives a short trial;
    the summary names it; a model of another robot is refused with the geometry named."""
    from cwbc.learn import HybridModel
    from cwbc_cli.main import cli

    HybridModel(RobotSpec.default()).save(tmp_path / "m" / "model.pt")
    out = tmp_path / "run"
    args = ["broncho", "navigate", "--targets", "RB1", "--time-limit", "0.3", "--samples", "8", "--no-gif"]
    res = CliRunner().invoke(cli, args + ["--model", str(tmp_path / "m"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["controller_model"] == f"learned: {tmp_path / 'm'}"
    assert _setup("assisted", s["config"], s["controller_model"]) == "learned model"
    HybridModel(make_spec([0.04, 0.05, 0.06])).save(tmp_path / "other" / "model.pt")
    res = CliRunner().invoke(cli, args + ["--model", str(tmp_path / "other"), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "another robot" in res.output
    assert not (tmp_path / "x" / "summary.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("target", ["RB1", "RB4", "LB4"])
def test_assisted_navigation_reaches_a_segmental_target_without_wall_contact(airway, target):
    """The whole pipeline (camera, monocular depth, lumen detection, planned path, whole-body MPPI
    with the route's wall, insertion stage) reaches the target with the body clear of the wall;
    the metrics are the plant's own body against the whole tree."""
    r = navigate_target(airway, RobotSpec.default(), target, "assisted", config=NavigationConfig(), seed=0)
    assert r.record["reached"]
    assert r.record["wall_contacts"] == 0
    tip = r.log["backbone"][-1, -1]
    assert np.linalg.norm(tip - airway.target(target).point) <= 0.5 * airway.branch(target).radius[-1]


@pytest.mark.slow
def test_assisted_navigation_with_the_cosserat_plant_reaches_a_target_without_wall_contact(airway):
    """The plant differs from the controller's model (gravity sag, tendon coupling: millimetres at
    the tip); with the measured shape's offset the assisted mode still reaches RB1 without contact.
    The log's backbone is the Cosserat rod's, not the model's."""
    spec = RobotSpec.default()
    r = navigate_target(airway, spec, "RB1", "assisted", config=NavigationConfig(plant="cosserat"), seed=0)
    assert r.record["reached"] and r.record["wall_contacts"] == 0
    q, X = r.log["q"][-1], r.log["backbone"][-1]
    base = r.log["base"][-1]
    model = base[:3, 3] + backbone(with_extension_limit(spec, 0.01), q, 10) @ base[:3, :3].T
    assert np.abs(X - model).max() > 1e-3
