"""Closed-loop runner: honest tip errors, seeds and jobs invariance, bad controllers, outputs, CLI."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

import cwbc
from cwbc.references import make_reference
from cwbc.sim import (
    SCENARIOS,
    NominalPlant,
    SimConfig,
    file_scenario,
    run_scenario,
    run_trial,
    run_trials,
    simulate,
    trial_seeds,
)
from cwbc.sim.scenarios import TrialSetup

FAST = SimConfig(dt=0.05, duration=0.5, check_reachability=False)


class DLS:
    """Damped least squares on the tip rows of the Jacobian: a test stand-in for MPPI."""

    def __init__(self, spec, seed=0, gain=0.7, damping=1e-3):
        self.spec, self.gain, self.damping = spec, gain, damping
        self.rng = np.random.default_rng(seed)
        self.resets = 0
        self.info = None

    def reset(self, seed=None):
        self.resets += 1

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        J = cwbc.jacobian(self.spec, q, points_per_segment=1)[-3:, :]
        e = tip_ref[0] - cwbc.tip(self.spec, q)
        dq = J.T @ np.linalg.solve(J @ J.T + self.damping**2 * np.eye(3), self.gain * e)
        dq += 1e-5 * self.rng.standard_normal(q.shape)  # makes the seed matter
        return self.spec.clip(q + dq)


def dls_factory(spec, seed):
    return DLS(spec, seed)


class Hold:
    """Never moves."""

    info = None

    def reset(self, seed=None):
        pass

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        return np.array(q, dtype=float)


class BadController(Hold):
    def __init__(self, value):
        self.value = value

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        return np.full_like(q, self.value)


class HalfwayPlant(NominalPlant):
    """A lagging plant: moves only half way toward each command."""

    def apply(self, q_cmd, dt):
        self.q = self.q + 0.5 * (np.asarray(q_cmd) - self.q)
        return self.q.copy()


def _setup(spec, duration=0.5, kind="circle"):
    ref = make_reference(kind, np.random.default_rng(0), duration=duration)
    return TrialSetup(scenario=kind, reference=ref, q0=spec.zero(), duration=duration)


def test_tip_error_is_measured_on_the_plant_against_the_reference_at_that_time(spec):
    setup = _setup(spec)
    res = run_trial(spec, setup, Hold(), config=FAST)
    a = res.arrays
    n = 10
    np.testing.assert_allclose(a["t"], 0.05 * np.arange(1, n + 1))
    np.testing.assert_allclose(a["tip_ref"], setup.reference(a["t"]))
    # the robot never moves: the error is the distance from the straight tip to the reference
    expect = np.linalg.norm(setup.reference(a["t"]) - cwbc.tip(spec, spec.zero()), axis=-1)
    np.testing.assert_allclose(a["tip_error"], expect, atol=1e-15)
    assert res.metrics["tip_max_m"] == pytest.approx(expect.max())
    assert res.metrics["tip_rmse_m"] == pytest.approx(math.sqrt(np.mean(expect**2)))


def test_lagging_plant_error_uses_plant_tip_not_command(spec):
    res = run_trial(spec, _setup(spec), DLS(spec), plant=HalfwayPlant(spec), config=FAST)
    a = res.arrays
    assert not np.allclose(a["q"], a["q_cmd"])
    np.testing.assert_allclose(a["tip"], cwbc.tip(spec, a["q"]), atol=1e-15)
    np.testing.assert_allclose(a["backbone"], cwbc.backbone(spec, a["q"], 10), atol=1e-15)
    np.testing.assert_allclose(a["tip_error"], np.linalg.norm(a["tip"] - a["tip_ref"], axis=-1), atol=1e-15)


def test_dls_tracking_converges_and_records_shapes(spec):
    cfg = SimConfig(dt=0.05, duration=3.0, settle_window=1.0, check_reachability=False)
    res = run_trial(spec, _setup(spec, 3.0), DLS(spec), config=cfg)
    a = res.arrays
    assert a["q"].shape == (60, spec.nq) and a["backbone"].shape == (60, 30, 3) and a["tip"].shape == (60, 3)
    assert res.metrics["tip_ss_max_m"] < 0.005 < res.metrics["tip_max_m"]
    assert res.metrics["step_time_median_s"] > 0
    assert np.all(spec.within_limits(a["q"]))


@pytest.mark.parametrize("value", [np.nan, 1.0])
def test_bad_controller_output_is_an_error_not_clipped(spec, value):
    with pytest.raises(ValueError, match="step 0"):
        run_trial(spec, _setup(spec), BadController(value), config=FAST)


def test_an_object_that_is_not_a_controller_is_refused(spec):
    class StepOnly:  # no reset, no info
        def step(self, q, tip_ref, shape_ref=None, obstacles=None):
            return q

    with pytest.raises(ValueError, match="must be a cwbc.control.Controller"):
        run_trial(spec, _setup(spec), StepOnly(), config=FAST)


def test_control_period_mismatch_is_an_error(spec):
    class WithConfig(Hold):
        class config:  # noqa: N801
            dt = 0.01
            horizon = 5

    with pytest.raises(ValueError, match="control period mismatch"):
        run_trial(spec, _setup(spec), WithConfig(), config=FAST)
    res = run_trial(spec, _setup(spec), WithConfig(), config=SimConfig(check_reachability=False))
    assert res.arrays["t"].size == 50  # dt = 0.01 s taken from the controller, 0.5 s trial


def test_seeds_reproduce_and_differ(spec):
    sc = SCENARIOS["ellipse"]
    a = run_trials(spec, sc, dls_factory, 2, seed=5, config=FAST)
    b = run_trials(spec, sc, dls_factory, 2, seed=5, config=FAST)
    c = run_trials(spec, sc, dls_factory, 2, seed=6, config=FAST)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.arrays["q"], y.arrays["q"])
        assert x.params == y.params
    assert a[0].params != a[1].params  # trials differ from each other
    assert a[0].params != c[0].params
    assert trial_seeds(5, 3) != trial_seeds(6, 3)
    assert [s for _, s in trial_seeds(5, 2)] == [s for _, s in trial_seeds(5, 3)[:2]]  # prefix-stable


def test_results_identical_for_jobs_1_and_2(spec):
    sc = SCENARIOS["obstacles"]
    cfg = SimConfig(dt=0.05, duration=0.3, settle_window=0.1, check_reachability=False)
    a = run_trials(spec, sc, dls_factory, 3, seed=11, jobs=1, config=cfg)
    b = run_trials(spec, sc, dls_factory, 3, seed=11, jobs=2, config=cfg)
    assert [r.index for r in b] == [0, 1, 2]
    for x, y in zip(a, b):
        assert x.params == y.params
        for key in x.arrays:
            if key != "step_time":
                np.testing.assert_array_equal(x.arrays[key], y.arrays[key], err_msg=key)
        mx = {k: v for k, v in x.metrics.items() if not k.startswith("step_time")}
        my = {k: v for k, v in y.metrics.items() if not k.startswith("step_time")}
        np.testing.assert_equal(mx, my)


def test_obstacle_and_reaching_trials_record_their_extras(spec):
    ob = run_trials(spec, SCENARIOS["obstacles"], dls_factory, 1, config=FAST)[0]
    assert ob.arrays["obstacles"].shape == (10, 2, 3) and ob.arrays["obstacle_radius"].shape == (2,)
    assert ob.arrays["clearance"].shape == (10,)
    assert ob.metrics["min_clearance_m"] == pytest.approx(ob.arrays["clearance"].min())
    re = run_trials(spec, SCENARIOS["reaching"], dls_factory, 1, config=FAST)[0]
    a = re.arrays
    assert a["shape_ref"].shape == (30, 3)
    np.testing.assert_allclose(a["tip_ref"], np.broadcast_to(a["shape_ref"][-1], a["tip_ref"].shape), atol=1e-15)
    for k in ("final_tip_error_m", "final_shape_error_m", "settling_time_tip_s", "settling_time_shape_s"):
        assert k in re.metrics
    assert re.metrics["final_shape_error_m"] == pytest.approx(a["shape_error"][-1])


def test_outputs_written_atomically_and_loadable(spec, tmp_path):
    res = run_scenario(
        spec,
        SCENARIOS["obstacles"],
        dls_factory,
        2,
        seed=3,
        config=SimConfig(dt=0.05, duration=0.4),
        out=tmp_path,
        figures=False,
    )
    names = sorted(os.listdir(tmp_path))
    assert names == [
        "provenance.json",
        "robot.toml",
        "summary.json",
        "trial_000.npz",
        "trial_001.npz",
        "trials.csv",
    ]  # no temp files
    rows = (tmp_path / "trials.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("trial,tip_rmse_m")
    summary = json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert summary["n_trials"] == 2 and len(summary["trials"]) == 2
    assert summary["robot"] == spec.to_dict()
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov == summary["provenance"] and prov["packages"]["numpy"] == np.__version__
    assert summary["aggregate"]["tip_rmse_m"]["mean"] == pytest.approx(res.aggregate["tip_rmse_m"]["mean"])
    assert summary["trials"][0]["reachability"]["n_unreachable"] == 0
    assert cwbc.RobotSpec.from_toml(tmp_path / "robot.toml") == spec
    with np.load(tmp_path / "trial_001.npz") as z:
        n = z["t"].shape[0]
        assert n == 8
        assert z["q"].shape == (n, spec.nq) and z["tip"].shape == (n, 3) and z["tip_ref"].shape == (n, 3)
        assert z["backbone"].shape == (n, 30, 3)
        assert z["obstacles"].shape == (n, 2, 3) and z["obstacle_radius"].shape == (2,)
        np.testing.assert_array_equal(z["q"], res.trials[1].arrays["q"])


def test_all_tracking_writes_one_folder_per_scenario(spec, tmp_path):
    simulate(
        spec,
        "all-tracking",
        dls_factory,
        1,
        config=SimConfig(dt=0.05, duration=0.2, check_reachability=False),
        out=tmp_path,
        figures=False,
    )
    top = json.loads((tmp_path / "summary.json").read_text())
    assert sorted(top["scenarios"]) == sorted(["circle", "curvy-edge", "ellipse", "butterfly", "helix"])
    for name in top["scenarios"]:
        assert (tmp_path / name / "trial_000.npz").exists()


def test_figures(spec, tmp_path):
    from cwbc.sim.plots import trial_gif

    res = run_scenario(spec, SCENARIOS["obstacles"], dls_factory, 2, config=FAST, out=tmp_path, gif=False)
    for p in res.figures:
        assert p.stat().st_size > 10_000 and p.read_bytes()[:4] == b"\x89PNG"
    gif = trial_gif(res.trials[0], tmp_path / "t.gif", frames=4)
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_file_scenario(spec, tmp_path):
    p = tmp_path / "ref.csv"
    p.write_text("t,x,y,z\n0,0,0,0.15\n0.5,0.01,0,0.14\n1.0,0.02,0.01,0.13\n")
    sc = file_scenario(p)
    res = run_trials(spec, sc, dls_factory, 1, config=SimConfig(dt=0.05))[0]
    assert res.arrays["t"][-1] == pytest.approx(1.0)
    np.testing.assert_allclose(res.arrays["tip_ref"][-1], [0.02, 0.01, 0.13])
    assert res.metrics["unreachable_points"] == 0


def test_unreachable_reference_points_are_reported_not_hidden(spec, tmp_path):
    p = tmp_path / "far.csv"
    p.write_text("t,x,y,z\n0,0,0,0.15\n0.5,0,0,0.30\n1.0,0,0,0.15\n")
    res = run_trials(spec, file_scenario(p), dls_factory, 1, config=SimConfig(dt=0.05))[0]
    bad = res.arrays["reference_unreachable"]
    # reachable tips have z <= 0.24 m (fully extended); the line goes up to 0.30 m
    np.testing.assert_array_equal(bad, res.arrays["tip_ref"][:, 2] > 0.24 + 2e-4)
    assert res.metrics["unreachable_points"] == int(bad.sum()) > 0
    assert res.reachability["max_distance_m"] == pytest.approx(0.06, abs=1e-6)
    assert res.metrics["tip_mean_reachable_m"] == pytest.approx(res.arrays["tip_error"][~bad].mean())


def test_bad_runner_arguments(spec):
    with pytest.raises(ValueError, match="n_trials"):
        run_trials(spec, SCENARIOS["circle"], dls_factory, 0)
    with pytest.raises(ValueError, match="jobs"):
        run_trials(spec, SCENARIOS["circle"], dls_factory, 1, jobs=0)
    with pytest.raises(ValueError, match="seed"):
        trial_seeds(-1, 2)
    with pytest.raises(ValueError, match="SimConfig.dt"):
        SimConfig(dt=-0.1)
    with pytest.raises(ValueError, match="unknown scenario"):
        simulate(spec, "square", dls_factory)


# ---------------------------------------------------------------------- with the real MPPI


def test_real_mppi_short_obstacle_trial(spec):
    from cwbc.sim import MPPIFactory

    res = run_trials(
        spec, SCENARIOS["obstacles"], MPPIFactory(), 1, seed=0, config=SimConfig(duration=1.0, check_reachability=False)
    )[0]
    assert res.arrays["t"].size == 20  # MPPIConfig default dt = 0.05 s
    assert res.metrics["min_clearance_m"] > 0.0


def test_real_mppi_results_identical_for_jobs_1_and_2(spec):
    from cwbc.sim import MPPIFactory

    cfg = SimConfig(duration=0.3, check_reachability=False)
    a = run_trials(spec, SCENARIOS["helix"], MPPIFactory(), 2, seed=9, jobs=1, config=cfg)
    b = run_trials(spec, SCENARIOS["helix"], MPPIFactory(), 2, seed=9, jobs=2, config=cfg)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.arrays["q"], y.arrays["q"])
    assert a[0].params["controller_seed"] != a[1].params["controller_seed"]


@pytest.mark.slow
def test_real_mppi_full_tracking_runs(spec, tmp_path):
    res = simulate(spec, "all-tracking", None, 2, seed=0, jobs=2, out=tmp_path, gif=False)
    for r in res:
        assert r.summary["reachability"]["total_unreachable_points"] == 0
        assert r.aggregate["tip_rmse_m"]["mean"] < 0.02  # a sanity bound, not the project's goal
        assert (tmp_path / r.scenario / "snapshots.png").exists()


def test_cli_simulate_end_to_end(tmp_path):
    from click.testing import CliRunner

    from cwbc_cli.main import cli

    out = tmp_path / "run"
    r = CliRunner().invoke(
        cli,
        [
            "simulate",
            "--scenario",
            "circle",
            "--trials",
            "2",
            "--duration",
            "0.5",
            "--out",
            str(out),
            "--no-figures",
            "--quiet",
            "--seed",
            "4",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "tip RMSE (mm)" in r.output and "circle" in r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["controller"]["controller"] == "mppi"
    assert summary["config"]["controller"]["mppi"]["dt"] == 0.05
    assert (out / "trial_001.npz").exists() and (out / "robot.toml").exists()


def test_cli_reference_file_and_config(tmp_path):
    from click.testing import CliRunner

    from cwbc_cli.main import cli

    ref = tmp_path / "r.csv"
    ref.write_text("t,x,y,z\n0,0,0,0.15\n0.4,0.01,0.0,0.145\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[mppi]\nsamples = 64\ndt = 0.02\n[weights]\nw_tip = 200.0\n[sim]\nsettle_window = 0.1\n")
    out = tmp_path / "mine"
    r = CliRunner().invoke(
        cli, ["simulate", "--reference", str(ref), "--config", str(cfg), "--out", str(out), "--no-figures", "--quiet"]
    )
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["sim"]["dt_used"] == 0.02 and s["config"]["controller"]["mppi"]["samples"] == 64
    assert s["config"]["controller"]["weights"]["w_tip"] == 200.0
    assert len(s["trials"][0]["metrics"]) > 0
    with np.load(out / "trial_000.npz") as z:
        assert z["t"].size == 20
    # the configuration written into the folder loads back to the same settings
    from cwbc.sim import load_config_file

    f1, s1 = load_config_file(cfg)
    f2, s2 = load_config_file(out / "config.toml")
    assert f2.config == f1.config and f2.weights == f1.weights
    assert s2.settle_window == s1.settle_window and s2.dt == 0.02


@pytest.mark.parametrize(
    "args, match",
    [
        (["--scenario", "circle", "--reference", "x.csv"], "not both"),
        (["--reference", "BAD"], "header"),
        (["--scenario", "circle", "--config", "CFG"], "unknown MPPI setting"),
    ],
)
def test_cli_errors(tmp_path, args, match):
    from click.testing import CliRunner

    from cwbc_cli.main import cli

    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[mppi]\nsampels = 3\n")
    args = [str(bad) if a == "BAD" else str(cfg) if a == "CFG" else a for a in args]
    r = CliRunner().invoke(cli, ["simulate", *args, "--out", str(tmp_path / "o"), "--no-figures", "--quiet"])
    assert r.exit_code != 0
    assert match in r.output
    assert "Traceback" not in r.output
