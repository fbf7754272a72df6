"""Ensembles of perturbed copies of a trial: copy 0 is the plain trial bit for bit, the other
copies start 1e-9 m away and are deterministic, the per-target and per-run aggregates are right
on hand-made records, and a bad ensemble size is a clear error."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from click.testing import CliRunner

from cwbc.broncho.navigation import NavigationConfig, navigate_target, run_navigation, run_study, study_from_dirs
from cwbc.broncho.navigation.ensemble import (
    PERTURBATION_M,
    check_ensemble,
    ensemble_csv,
    ensemble_markdown,
    ensemble_targets,
    ensemble_totals,
    perturbation,
)
from cwbc.broncho.navigation.study import copy_perturbation, study_table, summarize, trial_seeds
from cwbc.robot import RobotSpec

SHORT = dict(samples=64, image_size=48, time_limit=1.5, contact_points_per_segment=8, wall_grid_spacing=0.003)


def _load(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _no_wall_time(rec):
    return {k: v for k, v in rec.items() if k != "wall_time_s"}


def test_copy_zero_is_the_plain_trial_and_the_copies_start_perturbed_and_are_deterministic(airway, tmp_path):
    spec = RobotSpec.default()
    cfg = NavigationConfig(**SHORT)
    plain_dir, ens_dir = tmp_path / "plain", tmp_path / "study" / "assisted-balanced"
    plain = run_navigation(airway, spec, plain_dir, targets="RB1", seed=2, config=cfg, figures=False)
    ens = run_navigation(airway, spec, ens_dir, targets="RB1", seed=2, config=cfg, figures=False, ensemble=3)

    # copy 0 is the plain trial, every logged array bit for bit, and its record
    a, b = _load(plain_dir / "RB1.npz"), _load(ens_dir / "RB1.npz")
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k, strict=True)
    assert [_no_wall_time(r) for r in ens["targets"]] == [_no_wall_time(r) for r in plain["targets"]]
    assert ens["totals"] == plain["totals"] and "ensemble" not in plain

    # copies 1 and 2 start from the zero actuation moved by their own 1e-9 m perturbation
    c1, c2 = _load(ens_dir / "RB1.copy1.npz"), _load(ens_dir / "RB1.copy2.npz")
    for j, c in ((1, c1), (2, c2)):
        d = c["q0_perturbation"]
        np.testing.assert_array_equal(d, copy_perturbation(2, "RB1", j, spec.nq))
        assert np.linalg.norm(d) == pytest.approx(PERTURBATION_M, rel=1e-12)
        np.testing.assert_array_equal(c["q"][0], spec.zero() + d)
        assert not np.array_equal(c["q"][1:], a["q"][1:])  # the perturbation is carried through the trial
        assert np.abs(c["q"] - a["q"]).max() < 1e-4  # and stays small over 1.5 s of the trachea
    assert not np.array_equal(c1["q0_perturbation"], c2["q0_perturbation"])
    # the same random streams as the plain trial: the camera's depth scale and the MPPI seed
    assert trial_seeds(2, "RB1") == trial_seeds(2, "RB1")

    # deterministic: copy 1 again, alone, is the same to the bit
    again = navigate_target(airway, spec, "RB1", config=cfg, seed=2, copy=1)
    for k in ("q", "backbone", "clearance", "q0_perturbation"):
        np.testing.assert_array_equal(again.log[k], c1[k], err_msg=k, strict=True)
    assert again.record["copy"] == 1

    # the summary's ensemble, the copies' records, the tables; the study table reads them
    e = ens["ensemble"]
    assert e["copies"] == 3 and e["perturbation"]["norm_m"] == PERTURBATION_M
    assert [r["copy"] for r in ens["copies"]] == [0, 1, 2]
    assert e["targets"][0]["n_copies"] == 3 and e["totals"]["n_trials"] == 3
    assert json.loads((ens_dir / "summary.json").read_text())["ensemble"] == json.loads(json.dumps(e))
    assert (ens_dir / "ensemble.md").read_text().count("| RB1 | 0/3 |") == 1
    rows = list(csv.DictReader(io.StringIO((ens_dir / "ensemble.csv").read_text())))
    assert [r["name"] for r in rows] == ["RB1"] and rows[0]["n_copies"] == "3"
    study = study_from_dirs(tmp_path / "study")
    assert "0/3 (0 of 1 per copy)" in study["table"] and "### assisted-balanced: 3 copies per target" in study["table"]
    assert (tmp_path / "study" / "ensemble.csv").read_text().startswith("run,name,n_copies")
    assert not list(ens_dir.glob("*.tmp*"))


def test_perturbation_is_a_seeded_direction_of_the_stated_norm():
    ss = np.random.SeedSequence(7)
    a, b = perturbation(ss, 9), perturbation(np.random.SeedSequence(7), 9)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (9,) and np.linalg.norm(a) == pytest.approx(1e-9, rel=1e-12)
    assert np.linalg.norm(perturbation(ss, 9, size=2e-6)) == pytest.approx(2e-6, rel=1e-12)
    np.testing.assert_array_equal(copy_perturbation(1, "LB4", 0, 9), np.zeros(9))
    # distinct copies, targets and seeds get distinct directions
    d = [copy_perturbation(s, t, j, 9) for s, t, j in ((1, "LB4", 1), (1, "LB4", 2), (1, "LB5", 1), (2, "LB4", 1))]
    assert len({v.tobytes() for v in d}) == 4
    with pytest.raises(ValueError, match="copy must be"):
        copy_perturbation(1, "LB4", -1, 9)


def _rec(name, copy, reached, t, clear_mm, contacts):
    # hand-made episodes and penetrations: (contacts + 1) // 2 episodes, 0.1 mm per contact
    return {
        "name": name,
        "copy": copy,
        "reached": reached,
        "time_s": t,
        "min_clearance_m": clear_mm * 1e-3,
        "wall_contacts": contacts,
        "contact_episodes": (contacts + 1) // 2,
        "max_penetration_m": 1e-4 * contacts,
        "final_tip_error_m": 0.001,
        "path_length_m": 0.3,
    }


def test_aggregation_of_hand_made_copies():
    recs = [
        _rec("A", 0, True, 10.0, 0.5, 0),
        _rec("A", 1, True, 20.0, 0.4, 1),
        _rec("A", 2, False, 100.0, 0.3, 3),
        _rec("A", 3, True, 40.0, 0.9, 0),
        _rec("B", 0, False, 100.0, 1.0, 0),
        _rec("B", 1, False, 100.0, 2.0, 0),
        _rec("B", 2, False, 100.0, 3.0, 0),
        _rec("B", 3, False, 100.0, 4.0, 2),
    ]
    a, b = ensemble_targets(recs[::-1])  # the order of the records does not matter, only the copies
    assert a["name"] == "B" and b["name"] == "A"  # targets in the order they first appear
    a, b = b, a
    assert a["n_copies"] == 4 and a["reached"] == 3 and a["reached_fraction"] == 0.75
    assert a["reached_by_copy"] == [True, True, False, True]
    assert a["time_s"] == {"median": 20.0, "min": 10.0, "max": 40.0}  # over the reached copies only
    assert a["min_clearance_m"] == pytest.approx({"median": 0.45e-3, "min": 0.3e-3, "max": 0.9e-3})
    assert a["wall_contacts"] == {"median": 0.5, "min": 0.0, "max": 3.0}
    assert a["contact_episodes"] == {"median": 0.5, "min": 0.0, "max": 2.0}
    assert a["max_penetration_m"] == pytest.approx({"median": 0.05e-3, "min": 0.0, "max": 0.3e-3})
    assert b["reached"] == 0 and b["reached_fraction"] == 0.0 and b["time_s"] is None
    assert b["min_clearance_m"] == pytest.approx({"median": 2.5e-3, "min": 1e-3, "max": 4e-3})

    t = ensemble_totals(recs)
    assert (t["n_targets"], t["n_copies"], t["n_trials"], t["reached_trials"]) == (2, 4, 8, 3)
    assert t["reached_fraction"] == 3 / 8
    assert t["reached_per_copy"] == [1, 1, 0, 1]
    assert t["time_s_mean_per_copy"] == [10.0, 20.0, None, 40.0]
    assert t["time_s_mean_reached"] == pytest.approx(70 / 3) and t["time_s_std_reached"] == pytest.approx(
        np.std([10, 20, 40], ddof=1)
    )
    assert t["wall_contacts_mean"] == pytest.approx(6 / 8) and t["wall_contacts_total"] == 6
    assert t["contact_episodes_mean"] == pytest.approx(4 / 8) and t["contact_episodes_total"] == 4
    assert t["max_penetration_m"] == pytest.approx(0.3e-3)
    assert t["min_clearance_m"] == pytest.approx(0.3e-3)
    assert t["min_clearance_m_per_copy"] == pytest.approx([0.5e-3, 0.4e-3, 0.3e-3, 0.9e-3])
    assert (t["targets_reached_by_all"], t["targets_reached_by_any"], t["targets_mixed"]) == (0, 1, ["A"])

    md = ensemble_markdown([a, b])
    assert "| A | 3/4 | 20.0 [10.0, 40.0] | 0.45 [0.30, 0.90] | 0.05 [0.00, 0.30] | 0 [0, 2] | 0 [0, 3] |" in md
    assert "| B | 0/4 | - | 2.50 [1.00, 4.00] | 0.00 [0.00, 0.20] | 0 [0, 1] | 0 [0, 2] |" in md
    rows = list(csv.DictReader(io.StringIO(ensemble_csv([a, b], {"run": "x"}))))
    assert rows[0]["run"] == "x" and float(rows[0]["time_s_median"]) == 20.0 and rows[1]["time_s_median"] == ""
    assert float(rows[1]["min_clearance_m_max"]) == pytest.approx(4e-3)
    assert float(rows[1]["contact_episodes_max"]) == 1.0 and float(rows[0]["max_penetration_m_max"]) == pytest.approx(
        3e-4
    )

    # the study table gives the rates over the copies and their range per copy
    ens = {"copies": 4, "perturbation": {"norm_m": 1e-9}, "targets": [a, b], "totals": t}
    plain = [r for r in recs if r["copy"] == 0]
    row = {"label": "assisted-balanced", "mode": "assisted", "task": "balanced", "targets": plain}
    table = study_table([{**row, "totals": summarize(plain), "ensemble": ens}])
    assert (
        "| assisted-balanced | 0.5 +- 0.8 | 0.8 +- 1.2 | 3/8 (0–1 of 2 per copy) | 23.3 +- 15.3 (10.0–40.0) "
        "| 0.3 (0.30–0.90) | 0.30 |" in (table)
    )
    assert "the copies disagree on A" in table

    # records written before the episodes and the penetration were measured: "-" for those
    old = [{k: v for k, v in r.items() if k not in ("contact_episodes", "max_penetration_m")} for r in recs]
    t_old = ensemble_totals(old)
    assert t_old["contact_episodes_mean"] is None and t_old["max_penetration_m"] is None
    assert ensemble_targets(old)[0]["contact_episodes"] is None
    assert "| B | 0/4 | - | 2.50 [1.00, 4.00] | - | - | 0 [0, 2] |" in ensemble_markdown(ensemble_targets(old))

    # copies must be 0..n-1 for every target
    with pytest.raises(ValueError, match="copies"):
        ensemble_totals(recs[:-1])
    with pytest.raises(ValueError, match="copies"):
        ensemble_targets([_rec("A", 1, True, 1.0, 1.0, 0)])


@pytest.mark.parametrize("n", [0, -1, 1.5, True, "3"])
def test_ensemble_size_must_be_a_positive_integer(airway, tmp_path, n):
    with pytest.raises(ValueError, match=r"ensemble must be an integer >= 1"):
        check_ensemble(n)
    with pytest.raises(ValueError, match=r"ensemble must be an integer >= 1"):
        run_navigation(airway, RobotSpec.default(), tmp_path, targets="RB1", ensemble=n)
    with pytest.raises(ValueError, match=r"ensemble must be an integer >= 1"):
        run_study(airway, RobotSpec.default(), tmp_path, targets="RB1", ensemble=n)
    assert not list(tmp_path.iterdir())  # refused before anything ran


@pytest.mark.parametrize("command", ["navigate", "study"])
def test_cli_ensemble_option_refuses_zero_and_negative(tmp_path, command):
    from cwbc_cli.main import cli

    for bad in ("0", "-2"):
        res = CliRunner().invoke(cli, ["broncho", command, "--ensemble", bad, "--out", str(tmp_path / "x")])
        assert res.exit_code == 2 and "--ensemble" in res.output and "x>=1" in res.output
    assert not (tmp_path / "x").exists()
    res = CliRunner().invoke(cli, ["broncho", command, "--help"])
    assert "--ensemble" in res.output and "1e-9 m" in res.output


def test_study_runs_every_copy_of_every_run_in_one_map(airway, tmp_path):
    """run_study puts all its trials into one run_map (one progress count over every copy of every
    run), and each run's files are those run_navigation writes for it alone."""
    spec = RobotSpec.default()
    cfg = NavigationConfig(**{**SHORT, "time_limit": 0.5})
    runs = (("assisted", "balanced"), ("joystick", "balanced"))
    calls = []
    study = run_study(
        airway,
        spec,
        tmp_path / "s",
        targets="RB1",
        seed=4,
        config=cfg,
        runs=runs,
        ensemble=2,
        progress=lambda *a: calls.append(a[:3]),
    )
    assert calls[0] == (0, 4, "study") and [c[0] for c in calls] == [0, 1, 2, 3, 4]
    assert [r["label"] for r in study["runs"]] == ["assisted-balanced", "joystick"]
    assert all(r["ensemble"]["totals"]["n_trials"] == 2 for r in study["runs"])
    alone = run_navigation(
        airway, spec, tmp_path / "alone", mode="joystick", targets="RB1", seed=4, config=cfg, gif=False, ensemble=2
    )
    for f in ("RB1.npz", "RB1.copy1.npz"):
        a, b = _load(tmp_path / "s" / "joystick" / f), _load(tmp_path / "alone" / f)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{f}: {k}", strict=True)
    assert [_no_wall_time(r) for r in alone["copies"]] == [
        _no_wall_time(r) for r in json.loads((tmp_path / "s" / "joystick" / "summary.json").read_text())["copies"]
    ]
    text = (tmp_path / "s" / "study.md").read_text()
    assert "### assisted-balanced: 2 copies per target" in text and "### joystick: 2 copies per target" in text
    rows = list(csv.DictReader(io.StringIO((tmp_path / "s" / "ensemble.csv").read_text())))
    assert [(r["run"], r["name"]) for r in rows] == [("assisted-balanced", "RB1"), ("joystick", "RB1")]
