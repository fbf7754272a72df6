"""cwbc.sweep: the spec and its errors, a tiny simulate sweep (tables, resuming, an interrupted
run), the paired comparison against scipy and hand-checked cases, folder comparison, a tiny
broncho sweep, and the command line."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import stats

from cwbc import RobotSpec
from cwbc.experiment import SerialBackend
from cwbc.sim.runner import run_trials
from cwbc.sim.scenarios import get_scenario
from cwbc.sweep import (
    METRICS,
    SpecError,
    compare_dirs,
    compare_pairs,
    load_spec,
    parse_spec,
    plan_status,
    read_plan,
    run_sweep,
    tables_from_dir,
)
from cwbc.sweep.tables import metric_info
from cwbc_cli.main import cli

ROOT = Path(__file__).resolve().parent.parent

#: A tiny simulate sweep: 2 scenarios x 2 trials, under two compare arms (8 trials, ~0.1 s each).
TINY = """
kind = "simulate"
trials = 2
[grid]
seed = [3]
scenario = ["circle", "obstacles"]
[settings]
"sim.duration" = 0.5
"sim.check_reachability" = false
"mppi.samples" = 100
[compare]
a = { "mppi.lq_guide" = 0.75 }
b = { "mppi.lq_guide" = 0.0 }
"""

TIMING = {"step_time_median_s", "step_time_p95_s"}  # wall-clock, differ run to run


class Counting:
    """A progress callback that counts the finished trials it is told about."""

    def __init__(self) -> None:
        self.finished = 0
        self.total: int | None = None

    def __call__(self, done: int, total: int, label: str, info: str = "") -> None:
        self.total = total
        if done > 0:
            self.finished += 1


def _stored(out: Path) -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in (out / "trials").glob("*.json")}


# ------------------------------------------------------------------------------------ spec
def test_spec_grid_cells_and_settings():
    s = parse_spec(TINY, "tiny.toml")
    assert s.kind == "simulate" and len(s.cells) == 4 and s.n_trials == 8
    assert {(c.coords["scenario"], c.arm) for c in s.cells} == {
        ("circle", "a"),
        ("circle", "b"),
        ("obstacles", "a"),
        ("obstacles", "b"),
    }
    for c in s.cells:  # every cell carries its settings, and the configs are built from them
        assert c.settings["mppi.samples"] == 100 and c.settings["sim.duration"] == 0.5
        assert c.payload["factory"].config.lq_guide == (0.75 if c.arm == "a" else 0.0)
        assert c.payload["sim"].duration == 0.5
        assert c.setup["mppi"]["samples"] == 100
    # dotted names written unquoted (nested TOML tables) are the same settings, hence the same keys
    unquoted = TINY.replace('"sim.duration"', "sim.duration").replace('"mppi.samples"', "mppi.samples")
    assert [c.trial_keys() for c in parse_spec(unquoted).cells] == [c.trial_keys() for c in s.cells]
    # 2 and 2.0 s resolve to the same SimConfig, hence the same trials
    assert parse_spec(TINY.replace("0.5", "2")).cells[0].key == parse_spec(TINY.replace("0.5", "2.0")).cells[0].key
    # a trial's key does not depend on the rest of the grid or on the number of trials
    small = parse_spec(
        TINY.replace('scenario = ["circle", "obstacles"]', 'scenario = ["circle"]').replace("2\n", "1\n")
    )
    assert small.cells[0].trial_keys()[0] == s.cells[0].trial_keys()[0]
    # all-tracking expands to the five tracking scenarios
    full = parse_spec('kind = "simulate"\n[grid]\nscenario = ["all-tracking"]\n')
    assert [c.coords["scenario"] for c in full.cells] == ["circle", "curvy-edge", "ellipse", "butterfly", "helix"]


@pytest.mark.parametrize(
    "text, expected",
    [
        ('kind = "simulate"\n[grid.settings]\n"mppi.lambda_" = [0.1]\n', ["mppi.lambda_", "temperature", "lq_guide"]),
        ('kind = "simulate"\n[settings]\n"weights.nope" = 1.0\n', ["weights.nope", "w_tip"]),
        ('kind = "simulate"\n[settings]\nfoo = 1\n', ["foo", "mppi.", "sim."]),
        ('kind = "broncho"\n[settings]\n"navigation.safety_margin_m" = 0.001\n', ["safety_margin_m", "shield_margin"]),
        ('kind = "simulate"\n[grid]\ncolour = ["red"]\n', ["colour", "scenario"]),
        ('kind = "simulate"\n[grid]\nscenario = ["square"]\n', ["square", "circle"]),
        ('kind = "broncho"\ntargets = ["XX1"]\n', ["XX1", "RB1"]),
        ('kind = "simulat"\n', ["kind", "simulate", "broncho"]),
    ],
)
def test_spec_unknown_names_are_named_with_the_accepted_ones(text, expected):
    with pytest.raises(SpecError) as e:
        parse_spec(text, "my.toml")
    msg = str(e.value)
    assert msg.startswith("my.toml")
    for word in expected:
        assert word in msg


@pytest.mark.parametrize(
    "text, expected",
    [
        ('kind = "simulate"\n[grid.settings]\n"mppi.samples" = ["many"]\n', ["mppi.samples", "'many'", ">= 2"]),
        ('kind = "simulate"\n[settings]\n"mppi.lq_guide" = 2.0\n', ["mppi.lq_guide", "[0, 1]"]),
        ('kind = "simulate"\n[settings]\n"sim.duration" = -1.0\n', ["sim.duration", "> 0"]),
        ('kind = "broncho"\n[settings]\n"navigation.time_limit" = "fast"\n', ["navigation.time_limit", "> 0"]),
        ('kind = "broncho"\n[settings]\n"navigation.joystick.steer_gain" = -1.0\n', ["steer_gain", ">= 0"]),
        ('kind = "simulate"\n[grid.settings]\n"sim.duration" = 2.0\n', ["sim.duration", "list"]),
        ('kind = "simulate"\n[grid]\nseed = [0, -1]\n', ["seed", "non-negative"]),
        ('kind = "simulate"\ntrials = 0\n', ["trials", ">= 1"]),
        ('kind = "simulate"\n[settings]\n"mppi.horizon" = 3\n"mppi.noise_knots" = 5\n', ["noise_knots", "horizon = 3"]),
    ],
)
def test_spec_bad_values_name_the_field_and_range(text, expected):
    with pytest.raises(SpecError) as e:
        parse_spec(text, "my.toml")
    for word in expected:
        assert word in str(e.value)


def test_spec_malformed_toml_names_file_and_line(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text('kind = "simulate"\n[grid]\nseed = [0, 1\nscenario = ["circle"]\n')
    with pytest.raises(SpecError, match=r"broken\.toml, line 4: malformed TOML"):
        load_spec(p)
    p.write_text('kind = "simulate"\n[grid]\nseed = [0, 1\n')
    with pytest.raises(SpecError, match=r"broken\.toml, line 3 \(the end of the file\): malformed TOML"):
        load_spec(p)
    with pytest.raises(ValueError, match="does not exist"):
        load_spec(tmp_path / "missing.toml")


def test_spec_broncho_joystick_takes_only_the_balanced_task():
    s = parse_spec(
        'kind = "broncho"\ntargets = ["RB1"]\n[grid]\nmode = ["assisted", "joystick"]\ntask = ["balanced", "clearance"]\n'
        '[settings]\nnavigation.joystick.steer_gain = 1.5\n"navigation.time_limit" = 5.0\n'
    )
    for c in s.cells:  # nested config fields reach the config, the other fields keep their defaults
        cfg = c.payload["config"]
        assert cfg.joystick.steer_gain == 1.5 and cfg.joystick.reaction_delay == 0.25 and cfg.time_limit == 5.0
    assert [(c.coords["mode"], c.coords["task"]) for c in s.cells] == [
        ("assisted", "balanced"),
        ("assisted", "clearance"),
        ("joystick", "balanced"),
    ]


def test_examples_parse():
    for p in sorted((ROOT / "examples" / "sweeps").glob("*.toml")):
        s = load_spec(p)
        assert s.cells, p
        if "[compare]" in p.read_text():  # a spec with two arms pairs them
            assert s.arms is not None, p


# ------------------------------------------------------------------------- simulate sweep
def test_tiny_simulate_sweep_tables_resume_and_identity(tmp_path):
    spec = parse_spec(TINY, "tiny.toml")
    out = tmp_path / "sweep"
    count = Counting()
    res = run_sweep(spec, out, jobs=1, progress=count)
    assert (res["ran"], res["reused"]) == (8, 0) and count.finished == 8 and count.total == 8
    for name in ("sweep.json", "spec.toml", "provenance.json", "tables.json", "tables.md", "paired.json", "paired.md"):
        assert (out / name).is_file(), name
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["sweep"]["ran"] == 8 and prov["backend"]["backend"] == "serial"
    stored = _stored(out)
    assert len(stored) == 8

    # a cell's trial i is trial i of `cwbc simulate --seed 3` with the same settings
    cell = next(c for c in spec.cells if c.coords["scenario"] == "obstacles" and c.arm == "b")
    direct = run_trials(
        RobotSpec.default(),
        get_scenario("obstacles"),
        cell.payload["factory"],
        2,
        seed=3,
        config=cell.payload["sim"],
        plant_factory=cell.payload["plant"],
    )
    for t, k in zip(cell.trials, cell.trial_keys(), strict=True):
        got = stored[k]["metrics"]
        want = direct[t].metrics
        assert set(got) == set(want)
        for m in set(want) - TIMING:
            if isinstance(want[m], float) and math.isnan(want[m]):
                assert got[m] is None, m  # JSON has no NaN: stored as null
            else:
                assert got[m] == want[m], m

    # the tables are the mean and spread of the stored trials, per cell
    tables = json.loads((out / "tables.json").read_text())
    plan = read_plan(out)
    for row in tables["metrics"]["tip_rmse_m"]["rows"]:
        vals = [stored[k]["metrics"]["tip_rmse_m"] for k in plan["cells"][row["cell"]]["trial_keys"]]
        assert row["n"] == 2 and row["mean"] == pytest.approx(np.mean(vals), rel=1e-12)
        assert row["std"] == pytest.approx(np.std(vals, ddof=1), rel=1e-12)
        assert row["coords"]["scenario"] in ("circle", "obstacles") and row["arm"] in ("a", "b")
    clear = tables["metrics"]["min_clearance_m"]["rows"]
    assert {r["coords"]["scenario"]: r["n"] for r in clear if r["arm"] == "a"} == {"circle": 0, "obstacles": 2}
    csv = (out / "tables" / "tip_rmse_m.csv").read_text().splitlines()
    assert csv[0].startswith("cell,seed,scenario,plant,arm,setup_key") and len(csv) == 5
    assert "### tip_rmse_m (mm)" in (out / "tables.md").read_text()

    # resuming runs nothing new and gives the same tables
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "trials").iterdir()}
    count2 = Counting()
    res2 = run_sweep(spec, out, jobs=1, progress=count2)
    assert (res2["ran"], res2["reused"]) == (0, 8) and count2.finished == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "trials").iterdir()} == mtimes
    assert json.loads((out / "tables.json").read_text()) == tables
    assert plan_status(spec, out) == {"cells": 4, "trials": 8, "stored": 8, "to_run": 0}

    # a grown spec (one more trial per cell) runs only the new trials
    grown = parse_spec(TINY.replace("trials = 2", "trials = 3"))
    count3 = Counting()
    res3 = run_sweep(grown, out, progress=count3)
    assert (res3["ran"], res3["reused"]) == (4, 8) and count3.finished == 4

    # the paired comparison agrees with scipy called directly on the same numbers
    paired = json.loads((out / "paired.json").read_text())
    assert paired["pairs"] == 6
    plan = read_plan(out)
    stored = _stored(out)
    by = {
        (json.dumps(c["coords"], sort_keys=True), t): stored[k]
        for c in plan["cells"]
        for t, k in zip(c["trials"], c["trial_keys"], strict=True)
        if c["arm"] == "a"
    }
    pairs = [
        (by[(json.dumps(c["coords"], sort_keys=True), t)], stored[k])
        for c in plan["cells"]
        if c["arm"] == "b"
        for t, k in zip(c["trials"], c["trial_keys"], strict=True)
    ]
    for name in ("tip_rmse_m", "tip_mean_m", "min_clearance_m"):
        m = metric_info("simulate", name)
        ab = [(ra["metrics"][name], rb["metrics"][name]) for ra, rb in pairs if ra["metrics"].get(name) is not None]
        d = np.array([b - a for a, b in ab])
        tol = m.tolerance
        better = d > tol if m.direction == "higher" else d < -tol
        worse = d < -tol if m.direction == "higher" else d > tol
        r = paired["metrics"][name]
        assert r["pairs"] == len(ab) and r["wins"] == int(better.sum()) and r["losses"] == int(worse.sum())
        assert r["ties"] == len(ab) - r["wins"] - r["losses"]
        if r["wins"] + r["losses"]:
            want = stats.wilcoxon(np.where(np.abs(d) <= tol, 0.0, d), zero_method="wilcox").pvalue
            assert r["p"] == pytest.approx(want, rel=1e-12)


class _Interrupted(SerialBackend):
    """Serial trials, then a Ctrl-C after ``n`` of them."""

    def __init__(self, n: int) -> None:
        self.n = n

    def imap(self, fn, tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, Any]]:
        for i, res in super().imap(fn, tasks):
            if i == self.n:
                raise KeyboardInterrupt
            yield i, res


def test_interrupted_sweep_keeps_finished_trials_and_resumes(tmp_path):
    spec = parse_spec(TINY.replace("[compare]", "[nocompare]").split("[nocompare]")[0])
    out = tmp_path / "sweep"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, jobs=_Interrupted(3))
    assert len(_stored(out)) == 3
    part = tables_from_dir(out)  # the tables of what is stored so far, running nothing
    assert (part["stored"], part["trials"]) == (3, 4)
    rows = part["tables"]["metrics"]["tip_rmse_m"]["rows"]
    assert sorted(r["stored"] for r in rows) == [1, 2] and all(r["n"] == r["stored"] for r in rows)
    count = Counting()
    res = run_sweep(spec, out, progress=count)
    assert (res["ran"], res["reused"]) == (1, 3) and count.finished == 1 and res["paired"] is None


def test_identical_settings_are_all_ties_and_run_once(tmp_path):
    text = TINY.replace('b = { "mppi.lq_guide" = 0.0 }', 'b = { "mppi.lq_guide" = 0.75 }')
    res = run_sweep(parse_spec(text), tmp_path / "same")
    assert (res["ran"], res["reused"]) == (4, 0)  # both arms resolve to the same 4 trials, run once
    p = res["paired"]
    assert p["pairs"] == 4
    for name, r in p["metrics"].items():
        assert r["wins"] == r["losses"] == 0 and r["ties"] == r["pairs"] > 0, name
        assert r["p"] is None and "tie" in r["note"]
    # the same folder against itself: every pair ties
    d = compare_dirs(tmp_path / "same", tmp_path / "same")
    assert d["pairs"] == 8 and all(r["wins"] == r["losses"] == 0 for r in d["metrics"].values())


def test_compare_dirs_pairs_the_same_trials(tmp_path):
    base = TINY.split("[compare]")[0]
    run_sweep(parse_spec(base + '"mppi.lq_guide" = 0.75\n'), tmp_path / "A")
    run_sweep(parse_spec(base + '"mppi.lq_guide" = 0.0\n'), tmp_path / "B")
    d = compare_dirs(tmp_path / "A", tmp_path / "B")
    arms = run_sweep(parse_spec(TINY), tmp_path / "C")["paired"]  # the same comparison as two arms
    assert d["pairs"] == arms["pairs"] == 4
    for name in ("tip_rmse_m", "tip_max_m", "min_clearance_m"):
        for k in ("wins", "losses", "ties", "p", "mean_a", "mean_b"):
            assert d["metrics"][name][k] == arms["metrics"][name][k], (name, k)
    with pytest.raises(ValueError, match="not a sweep folder"):
        compare_dirs(tmp_path / "A", tmp_path)


def _nav_summary(mode: str, task: str, copies: list[dict[str, Any]], blas: str) -> dict[str, Any]:
    """A navigation summary.json as `cwbc broncho navigate --ensemble` writes it (the fields the
    pairing reads)."""
    machine = {"cpu": "AMD EPYC", "blas": [{"architecture": blas}], "numpy_simd": {"baseline": ["X86_V2"]}}
    return {
        "format": "cwbc-navigation",
        "mode": mode,
        "task": task,
        "targets": [c for c in copies if c["copy"] == 0],
        "copies": copies,
        "provenance": {"git_commit": "0123456789abcdef", "git_dirty": False, "machine": machine},
    }


def _write_study(root: Path, reached: dict[str, list[bool]], blas: str, times: dict[str, list[float]]) -> None:
    """A study folder: study.json and one run folder per task, targets x copies."""
    root.mkdir(parents=True)
    (root / "study.json").write_text(json.dumps({"format": "cwbc-navigation-study"}))
    for task in ("balanced", "advance"):
        copies = [
            {"name": t, "copy": c, "reached": r, "time_s": times[t][c], "min_clearance_m": 1e-3, "contact_episodes": 0}
            for t, flags in reached.items()
            for c, r in enumerate(flags)
        ]
        (root / f"assisted-{task}").mkdir()
        (root / f"assisted-{task}" / "summary.json").write_text(
            json.dumps(_nav_summary("assisted", task, copies, blas))
        )


def test_compare_dirs_pairs_two_bronchoscopy_studies_run_target_and_copy(tmp_path):
    t = {"RB1": [30.0, 30.0, 31.0], "LB4": [60.0, 61.0, 62.0]}
    _write_study(tmp_path / "A", {"RB1": [True] * 3, "LB4": [True, False, False]}, "Haswell", t)
    # B: LB4 reached in copies 1 and 2 as well (2 wins per run), and RB1 one second slower in every copy
    tb = {"RB1": [31.0, 31.0, 32.0], "LB4": [60.0, 61.0, 62.0]}
    _write_study(tmp_path / "B", {"RB1": [True] * 3, "LB4": [True] * 3}, "Katmai", tb)
    d = compare_dirs(tmp_path / "A", tmp_path / "B")
    assert d["pairs"] == 12 and d["only_a"] == d["only_b"] == 0  # 2 runs x 2 targets x 3 copies
    r = d["metrics"]["reached"]
    assert (r["wins"], r["losses"], r["ties"]) == (4, 0, 8)
    assert r["p"] == pytest.approx(2 / 16, rel=1e-12)  # sign test, 4 of 4: 2 * (1/2)^4
    ts = d["metrics"]["time_s"]  # only where both reached: RB1 x 3 and LB4 copy 0, per run
    assert ts["pairs"] == 8 and ts["pairs_skipped"] == 4 and (ts["wins"], ts["losses"]) == (0, 6)
    assert set(d["by_setup"]) == {"assisted-balanced", "assisted-advance"}
    desc = d["descriptions"]
    assert "Haswell" in desc[str(tmp_path / "A")] and "Katmai" in desc[str(tmp_path / "B")]
    # a single navigate folder pairs with the study's run of the same mode and task
    one = tmp_path / "one"
    shutil.copytree(tmp_path / "B" / "assisted-advance", one)
    d1 = compare_dirs(tmp_path / "A", one)
    assert d1["pairs"] == 6 and d1["only_a"] == 6


def test_compare_dirs_refuses_what_is_not_a_result_folder(tmp_path):
    _write_study(tmp_path / "A", {"RB1": [True]}, "Haswell", {"RB1": [30.0]})
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a sweep folder"):
        compare_dirs(tmp_path / "A", tmp_path / "empty")
    run_sweep(parse_spec(TINY.split("[compare]")[0]), tmp_path / "S")
    with pytest.raises(ValueError, match="cannot pair a sweep folder with a navigation folder"):
        compare_dirs(tmp_path / "A", tmp_path / "S")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable navigation summary"):
        compare_dirs(tmp_path / "A", bad)


# ---------------------------------------------------------------------- paired, by hand
def test_compare_pairs_hand_checked():
    lower = metric_info("simulate", "tip_rmse_m")
    same = compare_pairs([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], lower, 0.0)
    assert (same["wins"], same["losses"], same["ties"], same["p"]) == (0, 0, 3, None)
    assert "tie" in same["note"]
    # b worse by 1 on all five pairs: the exact two-sided Wilcoxon p is 2 / 2^5
    worse = compare_pairs([0.0] * 5, [1.0] * 5, lower, 0.0)
    assert (worse["wins"], worse["losses"], worse["ties"]) == (0, 5, 0)
    assert worse["p"] == pytest.approx(2 / 32, rel=1e-12)
    # within the tolerance is a tie; beyond it, the direction decides
    clear = metric_info("simulate", "min_clearance_m")
    r = compare_pairs([0.020, 0.020, 0.020], [0.020005, 0.021, 0.019], clear, 1e-5)
    assert (r["wins"], r["losses"], r["ties"]) == (1, 1, 1)
    # success flags: sign test; b reaches 1 target a misses and misses 4 a reaches (1 tie):
    # P(X <= 1) + P(X >= 4) for X ~ Binomial(5, 1/2) = 12 / 32
    reached = metric_info("broncho", "reached")
    s = compare_pairs([1, 1, 1, 1, 0, 1], [0, 0, 0, 0, 1, 1], reached, 0.0)
    assert (s["wins"], s["losses"], s["ties"]) == (1, 4, 1)
    assert s["p"] == pytest.approx(12 / 32, rel=1e-12) and "sign test" in s["test"]
    empty = compare_pairs([], [], lower, 0.0)
    assert empty["pairs"] == 0 and empty["p"] is None


def test_metric_directions():
    d = {(k, m.name): m.direction for k, ms in METRICS.items() for m in ms}
    assert d[("simulate", "tip_rmse_m")] == "lower" and d[("simulate", "min_clearance_m")] == "higher"
    assert d[("broncho", "reached")] == "higher" and d[("broncho", "wall_contacts")] == "lower"
    assert d[("broncho", "time_s")] == "lower" and d[("broncho", "min_clearance_m")] == "higher"


def test_a_nested_metric_is_read_from_its_record_and_tabled():
    """``reregistration.error_m`` lives in the record's ``reregistration`` dict: it is read from
    there, tabled where trials have it, and missing (not zero) where they do not."""
    from cwbc.sweep.tables import build_tables, metric_values

    with_it = {"metrics": {"reached": True, "reregistration": {"error_m": 2e-4, "frames": 9}}}
    without = {"metrics": {"reached": False}}
    assert metric_values("broncho", "reregistration.error_m", with_it) == 2e-4
    assert metric_values("broncho", "reregistration.error_m", without) is None
    cell = {"index": 0, "coords": {"seed": 0}, "arm": None, "settings": {}, "setup_key": "s", "trial_keys": ["a", "b"]}
    plan = {"kind": "broncho", "cells": [cell], "axes": {"seed": [0]}}
    table = build_tables(plan, {"a": with_it, "b": without})["metrics"]["reregistration.error_m"]
    assert table["rows"][0]["n"] == 1 and table["rows"][0]["n_missing"] == 1 and table["rows"][0]["mean"] == 2e-4
    assert "reregistration.error_m" not in build_tables(plan, {"b": without})["metrics"]


# -------------------------------------------------------------------------- broncho sweep
def test_tiny_broncho_sweep(tmp_path):
    from cwbc.broncho.airway import make_airway
    from cwbc.broncho.navigation import NavigationConfig, navigate_target

    # 1 simulated second, and a coarse wall grid (3 mm; its build is most of a short trial's time)
    text = (
        'kind = "broncho"\ntargets = ["RB1", "RB2"]\n[grid]\nseed = [2]\n[settings]\n'
        '"navigation.time_limit" = 1.0\n"navigation.wall_grid_spacing" = 0.003\n'
    )
    res = run_sweep(parse_spec(text), tmp_path / "nav")
    assert res["ran"] == 2
    tables = res["tables"]["metrics"]
    assert tables["reached"]["rows"][0]["n"] == 2 and tables["wall_contacts"]["rows"][0]["n"] == 2
    stored = {r["trial"]: r for r in _stored(tmp_path / "nav").values()}
    cfg = NavigationConfig(time_limit=1.0, wall_grid_spacing=0.003)
    want = navigate_target(make_airway(None), RobotSpec.default(), "RB1", config=cfg, seed=2)
    for k, v in want.record.items():
        if k in ("name", "route", "wall_time_s"):
            continue
        assert stored["RB1"]["metrics"][k] == (pytest.approx(v, rel=0, abs=0) if isinstance(v, float) else v), k


# -------------------------------------------------------------------------------- the CLI
def test_cli_sweep_run_status_compare(tmp_path):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    out = tmp_path / "out"
    runner = CliRunner()
    r = runner.invoke(cli, ["sweep", str(spec), "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "ran 8, reused 0" in r.output and "Paired comparison: b vs a" in r.output
    r = runner.invoke(cli, ["sweep", "status", str(spec), "--out", str(out)])
    assert r.exit_code == 0 and "8 stored, 0 to run" in r.output
    r = runner.invoke(
        cli, ["sweep", "compare", str(out), str(out), "--tol", "tip_rmse_m=1e-3", "--out", str(tmp_path / "d")]
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "d" / "paired.json").read_text())["metrics"]["tip_rmse_m"]["tolerance"] == 1e-3
    r = runner.invoke(cli, ["sweep", "compare", str(out), str(out), "--tol", "tip_rmse_m"])
    assert r.exit_code != 0 and "METRIC=VALUE" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "simulate"\n[settings]\n"mppi.nope" = 1\n')
    r = runner.invoke(cli, ["sweep", str(bad), "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and "mppi.nope" in r.output and not (tmp_path / "x").exists()
    assert math.isfinite(json.loads((out / "tables.json").read_text())["metrics"]["tip_rmse_m"]["rows"][0]["mean"])


def test_results_do_not_depend_on_jobs(tmp_path):
    spec = parse_spec(TINY.split("[compare]")[0].replace('"circle", ', ""))
    run_sweep(spec, tmp_path / "serial", jobs=1)
    run_sweep(spec, tmp_path / "two", jobs=2)
    a, b = _stored(tmp_path / "serial"), _stored(tmp_path / "two")
    assert set(a) == set(b) and len(a) == 2
    for k in a:
        assert {m: v for m, v in a[k]["metrics"].items() if m not in TIMING} == {
            m: v for m, v in b[k]["metrics"].items() if m not in TIMING
        }
