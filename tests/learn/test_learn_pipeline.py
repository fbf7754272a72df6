"""The learning pipeline end to end (--quick profile), checkpoints and resume, bad inputs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cwbc import RobotSpec
from cwbc.learn.dataset import make_dataset, save_dataset
from cwbc.learn.hybrid import HybridModel
from cwbc.learn.train import TrainConfig, evaluate_model, quick_config, train_residual
from cwbc_cli.main import cli

from ..conftest import make_spec


@pytest.fixture(autouse=True)
def _few_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def small_data():
    return make_dataset(RobotSpec.default(), 48, seed=3, plant="cosserat", points_per_segment=4)


def test_quick_pipeline_cli(tmp_path):
    """make-dataset -> train-residual --quick -> eval-model -> export-model (l4casadi naive)."""
    runner = CliRunner()
    data = tmp_path / "train.npz"
    test = tmp_path / "test.npz"
    out = tmp_path / "model"
    r = runner.invoke(
        cli,
        [
            "make-dataset",
            "--plant",
            "cosserat",
            "--n",
            "60",
            "--seed",
            "1",
            "--out",
            str(data),
            "--pps",
            "4",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        cli,
        [
            "make-dataset",
            "--plant",
            "cosserat",
            "--n",
            "20",
            "--seed",
            "2",
            "--out",
            str(test),
            "--pps",
            "4",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        cli, ["train-residual", "--data", str(data), "--out", str(out), "--quick", "--seed", "0", "--no-progress"]
    )
    assert r.exit_code == 0, r.output
    assert "validation mean backbone error: nominal" in r.output
    for name in ("model.pt", "config.json", "metrics.json", "checkpoint.pt", "history.csv", "learning_curve.png"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    v = metrics["validation"]
    for model in ("nominal", "hybrid"):
        assert v[model]["mean_m"] > 0 and v[model]["max_m"] >= v[model]["mean_m"]
    assert v["nominal"]["mean_m"] > 5e-4  # the Cosserat plant is off the kinematic model
    assert v["hybrid"]["mean_m"] < v["nominal"]["mean_m"]  # even 40 iterations learn part of the residual
    assert metrics["training"]["iterations_run"] == 40
    # the model folder names the code, the libraries and the data it was trained with
    assert metrics["provenance"]["packages"]["torch"] == torch.__version__
    assert metrics["data"]["n"] > 0 and len(metrics["data"]["digest"]) == 16
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["model"]["hidden"] == [32, 32] and cfg["points_per_segment"] == 4

    r = runner.invoke(cli, ["eval-model", "--model", str(out), "--data", str(test), "--json"])
    assert r.exit_code == 0, r.output
    ev = json.loads(r.output)
    assert ev["n_samples"] == 20 and ev["units"] == "m"
    assert set(ev["nominal"]) == {"mean_m", "max_m", "rmse_m", "tip_mean_m", "tip_max_m"}
    assert ev["hybrid"]["mean_m"] < ev["nominal"]["mean_m"]  # on held-out samples too
    r = runner.invoke(cli, ["eval-model", "--model", str(out), "--data", str(test)])
    assert r.exit_code == 0 and "hybrid" in r.output

    r = runner.invoke(cli, ["export-model", "--model", str(out), "--check", "1"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["max_abs_value_diff_m"] < 1e-5 and rep["max_abs_jacobian_diff"] < 1e-5


def test_quick_training_improves_on_training_data(small_data, tmp_path):
    cfg = dataclasses.replace(quick_config(0), iterations=60, lr=3e-3)
    res = train_residual(small_data, tmp_path / "m", cfg)
    assert res.history[0]["iteration"] == 0 and res.history[0]["train_mean_m"] is None  # the untrained model
    nominal_val = res.metrics["validation"]["nominal"]["mean_m"]  # closed form, float64
    assert res.history[0]["val_mean_m"] == pytest.approx(nominal_val, rel=1e-3)
    hist = res.history[1:]
    assert hist[-1]["train_mean_m"] < 0.8 * hist[0]["train_mean_m"]
    model = HybridModel.load(tmp_path / "m")
    np.testing.assert_array_equal(model.backbone(small_data.q[:3]), res.model.backbone(small_data.q[:3]))


def test_interrupted_training_resumes_bit_for_bit(small_data, tmp_path):
    cfg = dataclasses.replace(quick_config(7), iterations=30, eval_every=5, checkpoint_every=10)
    full = train_residual(small_data, tmp_path / "full", cfg)
    with pytest.raises(KeyboardInterrupt):
        train_residual(small_data, tmp_path / "cut", cfg, stop_after=13)
    # the interrupted run left a usable model and a checkpoint at the iteration it reached
    assert (tmp_path / "cut" / "model.pt").is_file()
    ck = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert ck["iteration"] == 13
    HybridModel.load(tmp_path / "cut").backbone(small_data.q[:2])
    with pytest.raises(ValueError, match="resume"):
        train_residual(small_data, tmp_path / "cut", cfg)
    with pytest.raises(ValueError, match="different training config"):
        train_residual(small_data, tmp_path / "cut", dataclasses.replace(cfg, lr=1e-2), resume=True)
    resumed = train_residual(small_data, tmp_path / "cut", cfg, resume=True)
    key = lambda hist: [(h["iteration"], h["train_loss_m"], h["val_mean_m"]) for h in hist]  # noqa: E731
    assert key(resumed.history) == key(full.history)  # exactly the same run (not only close)
    q = small_data.q[:5]
    np.testing.assert_array_equal(resumed.model.backbone(q), full.model.backbone(q))


def test_resume_refuses_other_data(small_data, tmp_path):
    cfg = dataclasses.replace(quick_config(0), iterations=10)
    with pytest.raises(KeyboardInterrupt):
        train_residual(small_data, tmp_path / "m", cfg, stop_after=3)
    other = small_data.subset(np.arange(40))
    with pytest.raises(ValueError, match="different data"):
        train_residual(other, tmp_path / "m", cfg, resume=True)


def test_seeds_reproduce_and_differ(small_data, tmp_path):
    cfg = dataclasses.replace(quick_config(1), iterations=5, eval_every=5)
    a = train_residual(small_data, tmp_path / "a", cfg)
    b = train_residual(small_data, tmp_path / "b", cfg)
    c = train_residual(small_data, tmp_path / "c", dataclasses.replace(cfg, seed=2))
    q = small_data.q[:4]
    np.testing.assert_array_equal(a.model.backbone(q), b.model.backbone(q))
    assert not np.array_equal(a.model.backbone(q), c.model.backbone(q))


def test_model_for_another_robot_is_refused(small_data, tmp_path):
    cfg = dataclasses.replace(quick_config(0), iterations=3, eval_every=3)
    train_residual(small_data, tmp_path / "m", cfg)
    other = make_spec([0.04, 0.04, 0.04], name="smaller")
    ds = make_dataset(other, 5, seed=0, plant="nominal", points_per_segment=4)
    save_dataset(tmp_path / "other.npz", ds)
    model = HybridModel.load(tmp_path / "m")
    with pytest.raises(ValueError, match=r"different robot \('smaller'\).*segments\[0\]\.l0 = 0.04 instead of 0.05"):
        evaluate_model(model, ds)
    r = CliRunner().invoke(cli, ["eval-model", "--model", str(tmp_path / "m"), "--data", str(tmp_path / "other.npz")])
    assert r.exit_code != 0 and "different robot" in r.output and "Traceback" not in r.output


def test_cli_bad_dataset_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, q=np.zeros((3, 8)), backbone=np.zeros((3, 30, 3)), points_per_segment=np.asarray(10))
    r = CliRunner().invoke(cli, ["train-residual", "--data", str(bad), "--out", str(tmp_path / "m"), "--quick"])
    assert r.exit_code != 0 and "'q' must have shape (N, 9)" in r.output
    r = CliRunner().invoke(cli, ["eval-model", "--model", str(tmp_path / "nope"), "--data", str(bad)])
    assert r.exit_code != 0


def test_missing_model_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        HybridModel.load(tmp_path)
    (tmp_path / "model.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable model file"):
        HybridModel.load(tmp_path)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"iterations": 0}, "iterations"),
        ({"val_fraction": 0.9}, "val_fraction"),
        ({"lr": -1.0}, "lr"),
        ({"lr_schedule": "step"}, "lr_schedule"),
        ({"dtype": "float16"}, "dtype"),
    ],
)
def test_train_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kwargs)


def test_train_config_roundtrip():
    c = quick_config(4)
    assert TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_help_has_examples():
    for cmd in ("make-dataset", "train-residual", "eval-model", "export-model"):
        r = CliRunner().invoke(cli, [cmd, "--help"])
        assert r.exit_code == 0 and "Examples:" in r.output


@pytest.mark.slow
def test_medium_training_beats_nominal_by_3x(tmp_path):
    """A few minutes: 800 Cosserat samples, a 64-64 network, 600 iterations."""
    data = make_dataset(RobotSpec.default(), 800, seed=11, plant="cosserat")
    cfg = dataclasses.replace(
        quick_config(0),
        iterations=600,
        batch_size=128,
        eval_every=100,
        checkpoint_every=300,
        model=dataclasses.replace(quick_config().model, hidden=(64, 64)),
    )
    res = train_residual(data, tmp_path / "m", cfg)
    v = res.metrics["validation"]
    assert v["mean_error_ratio"] > 3.0, v
