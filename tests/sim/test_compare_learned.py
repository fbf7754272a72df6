"""`cwbc compare` with a learned model on a robot that is not the model: the gradient MPC plans
with the hybrid through its CasADi export, MPPI through torch, and the rows say so."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cwbc import RobotSpec
from cwbc.control import GradientMPC, MPCConfig
from cwbc.learn.dataset import make_dataset
from cwbc.learn.hybrid import HybridModel
from cwbc.learn.train import quick_config, train_residual
from cwbc.sim.compare import ComparisonFactory, _learned_casadi
from cwbc_cli.main import cli

SPEC = RobotSpec.default()
PPS = 4


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        data = make_dataset(SPEC, 40, seed=3, plant="cosserat", points_per_segment=PPS)
        out = tmp_path_factory.mktemp("model")
        train_residual(data, out, dataclasses.replace(quick_config(0), iterations=15))
    finally:
        torch.set_num_threads(n)
    return out


def test_mpc_plans_with_the_exported_hybrid_as_torch_predicts_it(model_dir):
    """The MPC's model (the CasADi export inside its NLP) is the torch hybrid to 1e-6 m."""
    hybrid = HybridModel.load(model_dir)
    mpc = GradientMPC(SPEC, MPCConfig(points_per_segment=PPS), model=_learned_casadi(str(model_dir), PPS))
    rng = np.random.default_rng(0)
    q = rng.uniform(SPEC.q_min, SPEC.q_max, size=(6, SPEC.nq))
    np.testing.assert_allclose(mpc._backbones(q), hybrid.backbone(q, PPS), atol=1e-6, rtol=0)
    # and it is not the kinematic model it replaces (the residual is there)
    plain = GradientMPC(SPEC, MPCConfig(points_per_segment=PPS))
    assert np.abs(plain._backbones(q) - mpc._backbones(q)).max() > 1e-5


def test_linear_mpc_takes_x0_and_j_from_the_fast_evaluator(model_dir):
    """The linear MPC's model through the compiled evaluator: the same backbone as torch (1e-12 m)
    and the same Jacobian as the CasADi export's exact one (1e-6)."""
    hybrid = HybridModel.load(model_dir)
    lin = _learned_casadi(str(model_dir), PPS, linear=True)
    exact = _learned_casadi(str(model_dir), PPS)
    mpc = GradientMPC(SPEC, MPCConfig(points_per_segment=PPS, model="linear"), model=lin)
    rng = np.random.default_rng(1)
    for q in rng.uniform(SPEC.q_min, SPEC.q_max, size=(3, SPEC.nq)):
        np.testing.assert_allclose(mpc._backbones(q[None])[0], hybrid.backbone(q, PPS), atol=1e-12, rtol=0)
        np.testing.assert_allclose(lin.jacobian(q).full(), exact.jacobian(q).full(), atol=1e-6, rtol=1e-5)
    q_next = mpc.step(SPEC.zero(), [0.03, 0.01, 0.135])
    assert mpc.info.success and np.all(np.isfinite(q_next))


def test_factory_gives_every_planner_the_model_and_labels_it(model_dir):
    path = str(model_dir)
    for name, label in (
        ("mppi", "learned (FastHybrid)"),
        ("mpc", "learned (CasADi export)"),
        ("pd", "kinematic"),
    ):
        f = ComparisonFactory(name, model_path=path, mpc=MPCConfig(points_per_segment=PPS))
        assert f.describe()["model"] == label
    fb = ComparisonFactory("mppi", model_path=path, shape_feedback=True)
    assert fb.describe()["model"] == "learned (FastHybrid) + shape feedback"
    assert ComparisonFactory("mpc", shape_feedback=True).describe()["shape_feedback"] is False
    with pytest.raises(ValueError, match="gain"):
        ComparisonFactory("mppi", shape_feedback=True, feedback_gain=0.0)


def test_quick_compare_on_the_cosserat_plant_with_a_learned_model(model_dir, tmp_path):
    out = tmp_path / "cmp"
    args = ["compare", "--scenario", "circle", "--controllers", "mppi,mpc", "--mpc-model", "linear"]
    args += ["--plant", "cosserat", "--lag-ms", "20", "--model", str(model_dir), "--shape-feedback"]
    args += ["--trials", "1", "--duration", "0.4", "--no-figures", "--quiet", "--out", str(out)]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    data = json.loads((out / "comparison.json").read_text())
    rows = {row["controller"]: row for row in data["rows"]}
    assert rows["mppi"]["plant"] == rows["mpc"]["plant"] == "cosserat+lag(0.02 s)"
    assert rows["mppi"]["model"] == "learned (FastHybrid) + shape feedback"
    assert rows["mpc"]["model"] == "learned (FastHybrid x0 and J)"  # --mpc-model linear
    assert sum(rows["mpc"]["solver_status_counts"].values()) == rows["mpc"]["solver_steps"] == 8
    for name in ("mppi", "mpc"):
        assert 0 < rows[name]["model_time_median_s"] < rows[name]["step_time_median_s"]
    assert rows["mpc"]["solve_time_median_s"] > 0 and rows["mppi"]["solve_time_median_s"] is None
    assert "learned" in (out / "comparison.md").read_text()
