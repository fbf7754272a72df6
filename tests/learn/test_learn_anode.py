"""The torch hybrid model: nominal part against numpy, batching of different lengths, config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import cwbc
from cwbc.learn.anode import HybridBackbone, HybridConfig, _SegmentODE
from cwbc.learn.hybrid import HybridModel
from cwbc.model.jacobian import exact_jacobian

from ..conftest import SPECS, TOL, random_q


@pytest.fixture(autouse=True)
def _few_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _randomize(module: HybridBackbone, seed: int, scale: float = 0.3) -> HybridBackbone:
    """Nonzero residual weights (the last layer starts at zero)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.residual.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
    return module


@pytest.mark.parametrize("solver", ["fixed_adams", "rk4"])
@pytest.mark.parametrize("batching", ["normalized", "masked"])
@pytest.mark.parametrize("name", sorted(SPECS))
def test_torch_nominal_matches_numpy_ode(name, solver, batching, rng):
    """f_theta = 0: the torch integration is the kinematic model (float64, < 1e-6 m).

    Step 1 mm for RK4; the 3rd/4th-order Adams PECE needs 0.5 mm for 1e-6 m at the most bent,
    shortest corner of the limits (at 1 mm it is 1.7e-6 m there)."""
    spec = SPECS[name]
    ds = 1e-3 if solver == "rk4" else 5e-4
    ds *= min(1.0, min(spec.l0) / 0.05)  # the same step per bending angle on smaller robots
    q = random_q(spec, rng, (32,))
    q[0] = spec.q_min  # shortest, most bent
    q[1] = spec.q_max
    cfg = HybridConfig(solver=solver, ds=ds, length_batching=batching, hidden=(8,))
    for residual in (False, True):  # True: untrained network, last layer at zero
        module = HybridBackbone(spec, cfg, residual=residual).double()
        with torch.no_grad():
            pts = module(torch.from_numpy(q), 5).numpy()
        ref = cwbc.backbone(spec, q, 5, method="ode", ds=ds)
        assert np.abs(pts - ref).max() < TOL["backend_agreement"]
        if name == "default":  # (the 5-segment robot bends 4 rad in 1 cm: ds = 1 mm is coarse there)
            assert np.abs(pts - cwbc.backbone(spec, q, 5)).max() < TOL["backend_agreement"]


def test_hybrid_model_nominal_jacobian(spec, rng):
    """The untrained HybridModel's central-difference Jacobian is the kinematic one."""
    model = HybridModel(spec, HybridConfig(solver="rk4", ds=1e-3, hidden=(8,)), points_per_segment=4)
    q = random_q(spec, rng, (2,))
    J = model.jacobian(q)
    Je = exact_jacobian(spec, q, 4)
    assert J.shape == (2, 3 * 12, spec.nq)
    assert np.abs(J - Je).max() < 1e-6 * np.abs(Je).max()
    assert model.backbone(q).shape == (2, 12, 3)
    assert model.tip(q[0]).shape == (3,)
    np.testing.assert_allclose(model.tip(q), cwbc.tip(spec, q), atol=TOL["backend_agreement"])


@pytest.mark.parametrize("solver", ["fixed_adams", "rk4"])
def test_masked_batching_holds_each_sample(spec, solver):
    """Different lengths in one batch: integrated to the longest, each sample's result is the
    same as integrating it alone (its state is held beyond its own length)."""
    cfg = HybridConfig(solver=solver, ds=0.002, length_batching="masked", hidden=(16, 16))
    module = _randomize(HybridBackbone(spec, cfg).double(), seed=1)
    short = np.array([-0.03, 0.01, -0.005] * 3)  # 0.02 m segments
    long_ = np.array([0.03, -0.012, 0.004] * 3)  # 0.08 m segments
    mid = np.array([0.0, 0.005, 0.005] * 3)
    q = torch.tensor(np.stack([short, long_, mid]))
    k, k_max = module.steps_per_point(module.l0[0] + q[:, 0], 0, 10)
    assert k.tolist() == [1, 4, 3] and k_max == 4  # really different step counts
    with torch.no_grad():
        together = module(q, 10)
        for b in range(3):
            alone = module(q[b : b + 1], 10)
            assert torch.abs(alone - together[b : b + 1]).max() < 1e-13
        # the residual really acts (so the hold is tested on the hybrid, not only the nominal ODE)
        nominal = HybridBackbone(spec, cfg, residual=False).double()(q, 10)
        assert torch.abs(nominal - together).max() > 1e-4


def test_masked_derivative_is_zero_beyond_own_length(spec):
    cfg = HybridConfig(length_batching="masked", hidden=(4,))
    module = _randomize(HybridBackbone(spec, cfg).double(), seed=2)
    B = 2
    U = torch.zeros(B, 3, 3, dtype=torch.float64)
    h = torch.tensor([0.001, 0.002], dtype=torch.float64)
    tau_end = torch.tensor([3.0, 8.0], dtype=torch.float64)
    f = _SegmentODE(U, h, tau_end, torch.zeros(B, dtype=torch.float64), module.residual, True, spec.nq)
    z = module.initial_state(torch.zeros(B, spec.nq, dtype=torch.float64))
    d = f(torch.tensor(5.0, dtype=torch.float64), z)
    assert torch.all(d[0] == 0) and torch.any(d[1] != 0)


def test_normalized_batching_is_batch_independent(spec, rng):
    cfg = HybridConfig(hidden=(16,))
    module = _randomize(HybridBackbone(spec, cfg).double(), seed=3)
    q = torch.from_numpy(random_q(spec, rng, (5,)))
    with torch.no_grad():
        together = module(q, 10)
        alone = torch.cat([module(q[b : b + 1], 10) for b in range(5)])
    assert torch.abs(together - alone).max() < 1e-13


def test_paper_architecture_sizes(spec):
    m = HybridBackbone(spec, HybridConfig(time_input=False))
    lin = [l for l in m.residual.net if isinstance(l, torch.nn.Linear)]
    assert [(l.in_features, l.out_features) for l in lin] == [(21, 256), (256, 256), (256, 21)]
    assert isinstance(m.residual.net[1], torch.nn.LeakyReLU) and isinstance(m.residual.net[-1], torch.nn.Tanh)
    assert HybridBackbone(spec).n_in == 22  # + arc length (default)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"solver": "dopri5"}, "solver"),
        ({"ds": 0.0}, "ds"),
        ({"hidden": ()}, "hidden"),
        ({"hidden": (8, -1)}, "hidden"),
        ({"length_batching": "pad"}, "length_batching"),
        ({"max_order": 2}, "max_order"),
        ({"out_scale_R": 0.0}, "out_scale_R"),
    ],
)
def test_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HybridConfig(**kwargs)


def test_config_roundtrip():
    c = HybridConfig(hidden=(12, 7), solver="rk4", ds=0.004)
    assert HybridConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="unknown key"):
        HybridConfig.from_dict({**c.to_dict(), "width": 3})
    assert dataclasses.replace(c, ds=0.002).ds == 0.002


def test_bad_q_shape(spec):
    model = HybridModel(spec, HybridConfig(hidden=(4,)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 9\)"):
        model.backbone(np.zeros(8))
    with pytest.raises(ValueError, match="NaN"):
        model.jacobian(np.full(9, np.nan))
