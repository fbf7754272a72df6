"""cwbc compare: identical trials for every controller, table files, CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from cwbc import RobotSpec
from cwbc.control.baselines import PolicyConfig, train_policy
from cwbc.sim.compare import CONTROLLERS, ComparisonFactory, parse_list, run_comparison, trial_success
from cwbc_cli.main import cli


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.default()


@pytest.fixture(scope="module")
def policy_dir(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("policy")
    train_policy(spec, PolicyConfig(iterations=20, n_states=300, batch=32, hidden=(8,)), out=out)
    return out


def test_run_comparison_writes_tables_on_identical_trials(spec, policy_dir, tmp_path):
    res = run_comparison(
        spec,
        "reaching,obstacles",
        "mppi,mpc,pd,policy",
        n_trials=2,
        seed=5,
        duration=0.3,
        out=tmp_path,
        policy_dir=policy_dir,
    )
    assert len(res.rows) == 8
    for name in ("comparison.md", "comparison.csv", "comparison.json", "error_reaching.png", "error_obstacles.png"):
        assert (tmp_path / name).exists(), name
    data = json.loads((tmp_path / "comparison.json").read_text())
    # identical references/targets and seeds for every controller
    for scen in ("reaching", "obstacles"):
        params = {}
        for t in data["trials"]:
            if t["scenario"] == scen:
                params.setdefault(t["trial"], []).append(t["params"])
        for plist in params.values():
            assert all(p == plist[0] for p in plist)
    rows = {(r["scenario"], r["controller"]): r for r in data["rows"]}
    mpc = rows[("reaching", "mpc")]
    assert mpc["solver_steps"] == 2 * 6 and sum(mpc["solver_status_counts"].values()) == 12
    assert rows[("reaching", "pd")]["solver_steps"] == 0
    assert "states" in rows[("reaching", "policy")]["training"]
    assert "min_clearance_m" in rows[("obstacles", "mppi")]
    with open(tmp_path / "comparison.csv") as f:
        assert len(list(csv.DictReader(f))) == 8
    md = (tmp_path / "comparison.md").read_text()
    assert "| mpc |" in md and "final shape (mm)" in md


def test_success_rule():
    assert trial_success("reaching", {"final_tip_error_m": 1e-3, "final_shape_error_m": 1e-3})
    assert not trial_success("reaching", {"final_tip_error_m": 1e-3, "final_shape_error_m": 3e-3})
    assert trial_success("tracking", {"tip_ss_mean_m": 1e-3})
    assert not trial_success("tracking", {"tip_ss_mean_m": float("nan")})
    assert not trial_success("obstacles", {"tip_ss_mean_m": 1e-3, "clearance_violations": 2})


def test_validation(spec):
    with pytest.raises(ValueError, match="unknown controller"):
        parse_list("mppi,lqr", CONTROLLERS, "controller")
    with pytest.raises(ValueError, match="at least one"):
        parse_list(" , ", CONTROLLERS, "controller")
    with pytest.raises(ValueError, match="policy_dir"):
        ComparisonFactory("policy")
    with pytest.raises(ValueError, match="policy_dir"):
        run_comparison(spec, "reaching", "policy", n_trials=1)
    with pytest.raises(ValueError, match="unknown scenario"):
        run_comparison(spec, "spiral", "mppi", n_trials=1)


def test_factories_build_every_controller(spec, policy_dir):
    q = spec.zero()
    for name in CONTROLLERS:
        f = ComparisonFactory(name, policy_dir=str(policy_dir) if name == "policy" else None)
        ctrl = f(spec, 3)
        out = ctrl.step(q, np.tile([0.01, 0.0, 0.149], (10, 1)))
        assert out.shape == (spec.nq,) and spec.within_limits(out)
        assert f.describe()["controller"] == name


def test_cli_compare_and_train_policy(tmp_path, policy_dir):
    r = CliRunner().invoke(cli, ["compare", "--help"])
    assert r.exit_code == 0 and "mpc<-mppi" in r.output
    r = CliRunner().invoke(cli, ["train-policy", "--help"])
    assert r.exit_code == 0 and "--out" in r.output
    r = CliRunner().invoke(
        cli,
        [
            "compare",
            "--scenario",
            "reaching",
            "--controllers",
            "pd,policy",
            "--trials",
            "1",
            "--duration",
            "0.2",
            "--policy",
            str(policy_dir),
            "--out",
            str(tmp_path / "c"),
            "--quiet",
            "--no-figures",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "| pd |" in r.output and (tmp_path / "c" / "comparison.json").exists()
    r = CliRunner().invoke(cli, ["compare", "--controllers", "nope", "--out", str(tmp_path / "d"), "--quiet"])
    assert r.exit_code != 0 and "unknown controller" in r.output
    r = CliRunner().invoke(
        cli,
        [
            "train-policy",
            "--out",
            str(tmp_path / "p"),
            "--iterations",
            "5",
            "--n-states",
            "50",
            "--batch",
            "8",
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "trained in" in r.output and (tmp_path / "p" / "policy.pt").exists()


def test_comparison_values_agree_with_simulate_and_rank_whole_body_over_tip_only(spec):
    """The comparison's MPPI row is what `cwbc simulate` measures for the same trial, and on the
    shape-constrained reaching task the whole-body controllers hold the shape that the tip-only
    PD cannot (the physics the comparison is for), all on the same target."""
    from cwbc.sim import MPPIFactory, SimConfig
    from cwbc.sim.runner import run_trials
    from cwbc.sim.scenarios import get_scenario

    res = run_comparison(spec, "reaching", "mppi,mpc,pd", n_trials=1, seed=5, duration=1.5)
    rows = {r["controller"]: r for r in res.rows}
    ref = run_trials(
        spec,
        get_scenario("reaching"),
        MPPIFactory(),
        1,
        seed=5,
        config=SimConfig(duration=1.5, check_reachability=False),
    )[0]
    mppi = rows["mppi"]
    assert mppi["final_tip_error_m"]["mean"] == pytest.approx(ref.metrics["final_tip_error_m"], rel=1e-12)
    assert mppi["final_shape_error_m"]["mean"] == pytest.approx(ref.metrics["final_shape_error_m"], rel=1e-12)
    for name in ("mppi", "mpc"):
        assert rows[name]["final_tip_error_m"]["mean"] < 1e-3 and rows[name]["final_shape_error_m"]["mean"] < 2e-3
        assert rows[name]["success_rate"] == 1.0
    assert rows["pd"]["final_shape_error_m"]["mean"] > 5 * rows["mppi"]["final_shape_error_m"]["mean"]
    assert rows["pd"]["success_rate"] == 0.0
    assert sum(rows["mpc"]["solver_status_counts"].values()) == rows["mpc"]["solver_steps"] == 30
