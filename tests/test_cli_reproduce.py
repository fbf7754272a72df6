"""`cwbc reproduce`: every row is a valid `cwbc simulate` command, and the page shows the numbers
of the summaries it read, with the command and the commit."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cwbc_cli.compare import compare_cmd
from cwbc_cli.reproduce import RECIPES, TRACKING, _command, _page
from cwbc_cli.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_every_row_is_a_valid_simulate_command(name, tmp_path):
    recipe = RECIPES[name]
    for row in recipe.rows:
        for sc in recipe.scenarios:
            args = _command(row, sc, 3, 1, tmp_path / row.key, "MODEL" if row.needs_model else None)
            for i, a in enumerate(args):  # configs are the repository's example files
                if a == "--config":
                    assert (ROOT / args[i + 1]).is_file(), args[i + 1]
                    args[i + 1] = str(ROOT / args[i + 1])
                if a == "--model":
                    args[i + 1] = str(tmp_path)
            cmd = compare_cmd if recipe.command == "compare" else simulate
            ctx = cmd.make_context(f"cwbc {recipe.command}", args)
            assert ctx.params["trials"] == 3
            assert ctx.params["scenarios" if recipe.command == "compare" else "scenario"] == sc


def _summary(values_m: list[float], key: str) -> dict:
    mean = sum(values_m) / len(values_m)
    std = math.sqrt(sum((v - mean) ** 2 for v in values_m) / len(values_m))
    return {
        "aggregate": {key: {"mean": mean, "std": std, "n": len(values_m)}},
        "trials": [{"metrics": {key: v}} for v in values_m],
    }


def test_table1_page_shows_the_summaries_numbers_and_its_provenance():
    recipe = RECIPES["table1"]
    res = {"guided": {sc: _summary([0.001, 0.003], "tip_rmse_m") for sc in TRACKING}}
    page = _page("table1", recipe, res, {"guided:all-tracking": ["--scenario", "all-tracking"]}, 2, "cwbc reproduce")
    assert "| QP-guided MPPI (the default) | nominal = the controller's model | kinematic | 2.00 ± 1.00 |" in page
    assert "| paper (its MPPI) |" in page and "5.6" in page
    assert "**Command:** `cwbc reproduce`" in page and "**Commit:** `" in page
    assert "`cwbc simulate --scenario all-tracking`" in page


def test_obstacles_page_counts_trials_against_the_requirements():
    recipe = RECIPES["obstacles"]
    obst = _summary([0.0215, 0.0195, 0.025], "min_clearance_m")
    ss = _summary([0.0008, 0.0012, 0.0009], "tip_ss_mean_m")
    obst["aggregate"].update(ss["aggregate"])
    for t, s in zip(obst["trials"], ss["trials"]):
        t["metrics"].update(s["metrics"])
    reach = _summary([0.0001, 0.0003], "final_tip_error_m")
    reach["trials"][0]["metrics"]["settling_time_tip_s"] = 0.5
    reach["trials"][1]["metrics"]["settling_time_tip_s"] = None  # never settled
    page = _page("obstacles", recipe, {"guided": {"obstacles": obst, "reaching": reach}}, {}, 3, "cwbc reproduce")
    assert "| 2 of 3 | 19.5 |" in page  # one trial came within 19.5 mm
    assert "| 2 of 3 |" in page.split("19.5 |", 1)[1]  # two steady means <= 1 mm
    assert "0.50 (1 of 2 never settled)" in page


def test_compare_page_shows_each_controller_with_its_model_and_solver_statuses():
    recipe = RECIPES["mppi-vs-mpc"]
    stat = {"mean": 0.0012, "std": 0.0001}
    rows = [
        {
            "scenario": sc,
            "controller": c,
            "model": "kinematic",
            "tip_rmse_m": stat,
            "tip_ss_mean_m": stat,
            "step_time_median_s": 0.002,
            "model_time_median_s": 0.0005,
            "solve_time_median_s": 0.01 if c == "mpc" else None,
            "solver_status_counts": {"Solve_Succeeded": 200} if c == "mpc" else {},
        }
        for sc in ("circle", "butterfly")
        for c in ("mppi", "mpc")
    ]
    res = {"ideal": {"comparison": {"controllers": ["mppi", "mpc"], "rows": rows}}}
    page = _page("mppi-vs-mpc", recipe, res, {"ideal:circle,butterfly": ["--scenario", "circle,butterfly"]}, 2, "x")
    assert "| nominal = the controller's model | mpc | kinematic | 1.20 ± 0.10 | 1.200 ± 0.100 |" in page
    assert "0.50 / 10.00, 0.50 / 10.00 | Solve_Succeeded: 400 |" in page
    assert "`cwbc compare --scenario circle,butterfly`" in page
