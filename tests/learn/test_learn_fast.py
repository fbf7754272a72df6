"""FastHybrid (compiled kernel and numpy) against the torch hybrid model: backbones, the
forward-mode Jacobian against torch autograd and central differences, MPPI with it, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cwbc import RobotSpec
from cwbc.control import MPPI, MPPIConfig
from cwbc.learn.anode import HybridConfig
from cwbc.learn.dataset import make_dataset
from cwbc.learn.fast import FastHybrid, load_fast
from cwbc.learn.hybrid import HybridModel
from cwbc.learn.train import quick_config, train_residual

from ..conftest import random_q

#: FastHybrid vs torch backbone (m): the same maths, only the summation order differs
VALUE_TOL_M = 1e-12
#: float64 forward-mode Jacobian vs torch autograd, relative to the largest entry
JAC64_TOL_REL = 1e-10
#: float32 tangent products: ~1e-7 relative (24-bit mantissa, sums of a few hundred terms)
JAC32_TOL_REL = 1e-5
#: torch central differences (eps 1e-6 m, the MPPI Jacobian) vs the exact Jacobian, relative;
#: looser than the kinematic model's 1e-6: a step across a LeakyReLU kink bends the quotient
JAC_CENTRAL_TOL_REL = 1e-3


@pytest.fixture(autouse=True)
def _few_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained in float32 (quick profile, 32-32 MLP): its weights are float32
    numbers, which the kernel's fused value row relies on."""
    data = make_dataset(RobotSpec.default(), 24, seed=4, plant="cosserat", points_per_segment=4)
    out = tmp_path_factory.mktemp("fast_model")
    train_residual(data, out, quick_config(seed=0, iterations=10), threads=1)
    return out, HybridModel.load(out)


def _random_model(spec, solver="fixed_adams", hidden=(20, 13), time_input=True, pps=3, seed=0):
    """Random float64 weights large enough that the residual bends the backbone a lot."""
    model = HybridModel(spec, HybridConfig(hidden=hidden, solver=solver, time_input=time_input), points_per_segment=pps)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.module.residual.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return model


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def _autograd(model, qs):
    return np.stack([model.autograd_jacobian(q) for q in qs])


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_trained_model_values_and_jacobian(trained, backend):
    _, model = trained
    spec = model.spec
    qs = random_q(spec, np.random.default_rng(1), (4,))
    fast = FastHybrid(model, backend=backend)
    assert fast.backend == backend
    if backend == "c":
        assert fast.float32_weights  # the fused float32-weight value row is the one under test
    x_t = model.backbone(qs)
    assert np.abs(fast.backbone(qs) - x_t).max() < VALUE_TOL_M
    x, J = fast.backbone_and_jacobian(qs)
    assert np.abs(x - x_t).max() < VALUE_TOL_M
    J_exact = _autograd(model, qs)
    tol = JAC32_TOL_REL if backend == "c" else JAC64_TOL_REL  # the kernel's default: float32 tangents
    assert _rel(J, J_exact) < tol
    assert _rel(fast.jacobian(qs), J_exact) < tol
    # the residual matters: the hybrid is not the kinematic model
    from cwbc import backbone

    assert np.abs(x_t - backbone(spec, qs, model.points_per_segment)).max() > 1e-5


def test_trained_model_float64_kernel_and_central_differences(trained):
    _, model = trained
    qs = random_q(model.spec, np.random.default_rng(2), (3,))
    fast = FastHybrid(model, backend="c", jacobian_precision="float64")
    _, J = fast.backbone_and_jacobian(qs)
    assert _rel(J, _autograd(model, qs)) < JAC64_TOL_REL
    assert _rel(J, model.jacobian(qs)) < JAC_CENTRAL_TOL_REL


@pytest.mark.parametrize("solver", ["fixed_adams", "explicit_adams", "rk4", "midpoint", "euler"])
@pytest.mark.parametrize("time_input", [True, False])
def test_solvers_match_torch(spec, solver, time_input):
    model = _random_model(spec, solver=solver, time_input=time_input)
    assert not FastHybrid(model).float32_weights  # float64 weights: the value row reads them
    qs = random_q(spec, np.random.default_rng(3), (3,))
    J_exact = _autograd(model, qs)
    x_t = model.backbone(qs)
    for backend, precision, tol in [("c", "float64", JAC64_TOL_REL), ("c", "float32", JAC32_TOL_REL)]:
        x, J = FastHybrid(model, backend=backend, jacobian_precision=precision).backbone_and_jacobian(qs)
        assert np.abs(x - x_t).max() < VALUE_TOL_M
        assert _rel(J, J_exact) < tol
    x, J = FastHybrid(model, backend="numpy").backbone_and_jacobian(qs)
    assert np.abs(x - x_t).max() < VALUE_TOL_M and _rel(J, J_exact) < JAC64_TOL_REL


def test_other_robots_and_samplings(any_spec):
    """1 to 5 segments (nq up to 15: more tangent rows than the kernel's fused block of 10)."""
    model = _random_model(any_spec, hidden=(9,), pps=2, seed=4)
    fast = FastHybrid(model, backend="c")
    qs = random_q(any_spec, np.random.default_rng(5), (2,))
    for pps in (None, 1, 5):
        x, J = fast.backbone_and_jacobian(qs, pps)
        x_t = model.backbone(qs, pps)
        assert x.shape == x_t.shape and J.shape == (2, x_t.shape[-2] * 3, any_spec.nq)
        assert np.abs(x - x_t).max() < VALUE_TOL_M
        Ja = np.stack([model.autograd_jacobian(q, pps) for q in qs])
        assert _rel(J, Ja) < JAC32_TOL_REL
    assert np.allclose(fast.tip(qs), model.tip(qs), rtol=0, atol=VALUE_TOL_M)


def test_shapes_and_chunks(spec):
    model = _random_model(spec, hidden=(8, 8))
    q = random_q(spec, np.random.default_rng(6), (2, 3))
    fast = FastHybrid(model, chunk=4)  # batches of 6 configurations in chunks
    x, J = fast.backbone_and_jacobian(q)
    assert x.shape == (2, 3, 9, 3) and J.shape == (2, 3, 27, 9)
    assert np.abs(x - model.backbone(q)).max() < VALUE_TOL_M
    x1, J1 = fast.backbone_and_jacobian(q[1, 2])
    assert x1.shape == (9, 3) and J1.shape == (27, 9)
    assert np.array_equal(x1, x[1, 2]) and np.array_equal(J1, J[1, 2])
    assert np.abs(fast.backbone(q) - model.backbone(q)).max() < VALUE_TOL_M


def test_mppi_plans_the_same_with_fast_and_torch_backbones(trained):
    """A drop-in model: identical backbones give MPPI's central differences the same Jacobian,
    so the same commands (only ``backbone`` is offered, whatever MPPI does with a model that
    also has ``backbone_and_jacobian``)."""
    from types import SimpleNamespace

    _, model = trained
    spec = model.spec
    fast = FastHybrid(model)
    cfg = MPPIConfig(samples=64, horizon=4, points_per_segment=model.points_per_segment)
    a = MPPI(spec, cfg, model=model)
    b = MPPI(spec, cfg, model=SimpleNamespace(spec=spec, backbone=fast.backbone))
    q = spec.zero()
    for _ in range(3):
        qa = a.step(q, [0.02, 0.01, 0.12])
        qb = b.step(q, [0.02, 0.01, 0.12])
        assert np.abs(qa - qb).max() < 1e-9
        q = qa


def test_pickles_as_its_model(trained):
    """A controller holding a FastHybrid can go to a joblib worker: it is rebuilt there."""
    import pickle

    _, model = trained
    fast = FastHybrid(model, jacobian_precision="float64")
    back = pickle.loads(pickle.dumps(fast))
    assert back.backend == fast.backend and back.jacobian_precision == "float64"
    q = random_q(model.spec, np.random.default_rng(10))
    x, J = fast.backbone_and_jacobian(q)
    x2, J2 = back.backbone_and_jacobian(q)
    assert np.array_equal(x, x2) and np.array_equal(J, J2)


def test_load_fast_caches_and_matches(trained):
    path, model = trained
    f1 = load_fast(path)
    assert load_fast(path) is f1
    q = random_q(model.spec, np.random.default_rng(7))
    assert np.abs(f1.backbone(q) - model.backbone(q)).max() < VALUE_TOL_M
    assert FastHybrid.load(path, backend="numpy").backend == "numpy"


def test_bad_input(spec):
    model = _random_model(spec, hidden=(4,))
    with pytest.raises(ValueError, match="cwbc.learn.HybridModel"):
        FastHybrid(object())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="length_batching='normalized'"):
        FastHybrid(HybridModel(spec, HybridConfig(hidden=(4,), length_batching="masked")))
    with pytest.raises(ValueError, match="backend must be one of"):
        FastHybrid(model, backend="gpu")
    with pytest.raises(ValueError, match="jacobian_precision must be one of"):
        FastHybrid(model, jacobian_precision="float16")
    with pytest.raises(ValueError, match="chunk"):
        FastHybrid(model, chunk=0)
    fast = FastHybrid(model)
    with pytest.raises(ValueError, match="q"):
        fast.backbone(np.zeros(4))
    with pytest.raises(ValueError, match="q"):
        fast.backbone_and_jacobian(np.full(9, np.nan))
    with pytest.raises(ValueError, match="points_per_segment"):
        fast.backbone(np.zeros(9), 0)


def test_without_a_compiler_auto_falls_back_to_numpy(spec, tmp_path, monkeypatch, caplog):
    from cwbc.learn import kernel

    monkeypatch.setattr(kernel, "_LIB", None)
    monkeypatch.setattr(kernel, "_FAILED", [])
    monkeypatch.setenv("CWBC_BUILD_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    model = _random_model(spec, hidden=(4,))
    with caplog.at_level("WARNING", logger="cwbc.learn.kernel"):
        fast = FastHybrid(model)
    assert fast.backend == "numpy" and "kernel unavailable" in caplog.text
    q = random_q(spec, np.random.default_rng(8))
    assert np.abs(fast.backbone(q) - model.backbone(q)).max() < VALUE_TOL_M
    with pytest.raises(RuntimeError, match="C compiler"):
        FastHybrid(model, backend="c")
    assert list(tmp_path.iterdir()) == []  # nothing half-written left behind


def test_portable_build_without_avx2_agrees(spec, tmp_path, monkeypatch):
    """The kernel compiled without -march=native (vector extensions instead of AVX2 intrinsics)."""
    from cwbc.learn import kernel

    monkeypatch.setattr(kernel, "_LIB", None)
    monkeypatch.setattr(kernel, "_FAILED", [])
    monkeypatch.setattr(kernel, "FLAGS", ("-O2",))
    monkeypatch.setenv("CWBC_BUILD_DIR", str(tmp_path))
    model = _random_model(spec, hidden=(12, 12))
    with torch.no_grad():  # float32 weights: the fused value row
        for p in model.module.residual.parameters():
            p.copy_(p.float().double())
    fast = FastHybrid(model, backend="c")
    assert fast.float32_weights and list(tmp_path.glob("*.so"))
    qs = random_q(spec, np.random.default_rng(9), (2,))
    x, J = fast.backbone_and_jacobian(qs)
    assert np.abs(x - model.backbone(qs)).max() < VALUE_TOL_M
    assert _rel(J, _autograd(model, qs)) < JAC32_TOL_REL
