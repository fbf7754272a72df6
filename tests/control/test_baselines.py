"""Baselines: torch kinematics vs cwbc.backbone, Jacobian PD, tip-only MPPI, the learned policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cwbc import RobotSpec, backbone, tip
from cwbc.control import MPPIConfig, Sphere
from cwbc.control._policy_torch import torch_backbone
from cwbc.control.baselines import JacobianPD, PDConfig, TipMPPI, tip_only_weights
from cwbc.control.policy import LearnedPolicy, PolicyConfig, load_policy, train_policy

from ..conftest import SPECS, random_q

TARGET = np.array([0.04, 0.0, 0.13])
TINY = dict(iterations=30, n_states=400, batch=64, hidden=(16,))


@pytest.mark.parametrize("name", sorted(SPECS))
def test_torch_backbone_matches_numpy_float64(name):
    spec = SPECS[name]
    rng = np.random.default_rng(7)
    q = random_q(spec, rng, (40,))
    q[0] = 0.0
    q[1] = 1e-9  # near straight: series branch
    for pps in (1, 4, 10):
        a = torch_backbone(spec, torch.tensor(q, dtype=torch.float64), pps).numpy()
        assert np.abs(a - backbone(spec, q, pps)).max() < 1e-9


def test_torch_backbone_gradient_finite_at_straight(spec):
    q = torch.zeros(spec.nq, dtype=torch.float64, requires_grad=True)
    torch_backbone(spec, q, 5)[-1].sum().backward()
    assert torch.all(torch.isfinite(q.grad))
    with pytest.raises(ValueError, match="entries"):
        torch_backbone(spec, torch.zeros(4, dtype=torch.float64))


def test_pd_reaches_a_tip_target_and_ignores_shape(spec):
    pd = JacobianPD(spec)
    q = spec.zero()
    shape = backbone(spec, spec.q_max * 0.5, 10)
    for _ in range(60):
        q = pd.step(q, TARGET, shape_ref=shape, obstacles=[Sphere([0.0, 0.0, 0.3], 0.01)])
        assert spec.within_limits(q)
    assert np.linalg.norm(tip(spec, q) - TARGET) < 1e-3
    with pytest.raises(ValueError, match="kp"):
        PDConfig(kp=0.0)
    with pytest.raises(ValueError, match="tip_ref"):
        pd.step(q, np.zeros((2, 2)))


def test_pd_respects_step_limit_and_bounds(spec):
    pd = JacobianPD(spec, PDConfig(max_step=1e-3))
    pd.set_bounds(spec.q_min * 0.2, spec.q_max * 0.2)
    q = spec.zero()
    for _ in range(20):
        q_new = pd.step(q, [0.2, 0.0, 0.05])
        assert np.abs(q_new - q).max() <= 1e-3 + 1e-15
        assert np.all(q_new <= spec.q_max * 0.2 + 1e-15) and np.all(q_new >= spec.q_min * 0.2 - 1e-15)
        q = q_new


def test_tip_mppi_has_only_tip_terms_and_drops_obstacles(spec):
    w = tip_only_weights()
    assert w.w_shape == 0 and w.w_obs == 0 and w.w_posture == 0 and w.w_tip > 0
    a = TipMPPI(spec, MPPIConfig(seed=2, samples=200))
    b = TipMPPI(spec, MPPIConfig(seed=2, samples=200))
    qa = qb = spec.zero()
    for _ in range(5):
        qa = a.step(qa, TARGET, shape_ref=backbone(spec, spec.q_max * 0.3, 10), obstacles=[Sphere(TARGET, 0.01)])
        qb = b.step(qb, TARGET)
    np.testing.assert_array_equal(qa, qb)
    a.set_weights(w_shape=5.0)  # stays tip-only
    assert a.weights.w_shape == 0


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    spec = RobotSpec.default()
    out = tmp_path_factory.mktemp("policy")
    pol = train_policy(spec, PolicyConfig(seed=1, **TINY), out=out)
    return spec, pol, out


def test_policy_training_record_and_files(tiny_policy):
    spec, pol, out = tiny_policy
    tr = pol.training
    assert tr.n_states == 400 and tr.iterations == 30 and tr.samples_seen == 30 * 64
    assert tr.train_time_s > 0 and np.isfinite(tr.final_loss)
    meta = json.loads((out / "policy.json").read_text())
    assert meta["training"]["n_states"] == 400
    assert (out / "history.csv").read_text().startswith("iteration,loss")


def test_policy_roundtrip_bounds_and_numpy_forward(tiny_policy):
    spec, pol, out = tiny_policy
    loaded = load_policy(out, spec)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = random_q(spec, rng)
        ref = tip(spec, random_q(spec, rng))
        a = pol.step(q, ref)
        np.testing.assert_allclose(loaded.step(q, ref), a, rtol=0, atol=1e-15)
        assert spec.within_limits(a)
    # the numpy forward pass equals the torch network
    q = random_q(spec, rng)
    bb = backbone(spec, q, 10)
    x = pol._scaler.inputs(np, q, bb[pol._idx], TARGET, bb[pol._idx])
    with torch.no_grad():
        y = pol._scaler.mid + pol._scaler.half * np.tanh(pol.net(torch.tensor(x)).numpy())
    np.testing.assert_allclose(pol._forward_np(x), y, atol=1e-12)


def test_policy_training_is_seeded_and_reports_progress(tiny_policy):
    spec, pol, _ = tiny_policy
    calls = []
    threads = torch.get_num_threads()
    again = train_policy(spec, PolicyConfig(seed=1, **TINY), progress=lambda *a: calls.append(a))
    for k, v in pol.net.state_dict().items():
        assert torch.equal(v, again.net.state_dict()[k])
    assert [c[:3] for c in calls] == [(i, 30, "train-policy") for i in range(31)]
    assert calls[-1][3].startswith("loss ")
    assert torch.get_num_threads() == threads  # set for the loop, restored after it


def test_policy_validation(tmp_path, spec):
    with pytest.raises(ValueError, match="input_points_per_segment"):
        PolicyConfig(input_points_per_segment=3)
    with pytest.raises(ValueError, match="obstacle"):
        PolicyConfig(obstacle=(0.0, 0.0))
    with pytest.raises(ValueError, match="far_fraction"):
        PolicyConfig(far_fraction=2.0)
    with pytest.raises(ValueError, match="policy.pt"):
        load_policy(tmp_path)


def test_policy_with_obstacle_term_trains(spec):
    pol = train_policy(spec, PolicyConfig(obstacle=(0.0, 0.04, 0.1, 0.01), **TINY))
    assert isinstance(pol, LearnedPolicy) and np.isfinite(pol.training.final_loss)
