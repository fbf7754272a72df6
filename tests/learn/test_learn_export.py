"""The hybrid model in CasADi (through l4casadi) against torch: values and Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cwbc.learn.anode import HybridConfig
from cwbc.learn.export import check_export, export_symbolic
from cwbc.learn.hybrid import HybridModel
from cwbc.model.symbolic import symbolic_model

from ..conftest import TOL, random_q

#: CasADi (l4casadi) vs torch, values (m) and Jacobians (m/m); the issue asks for 1e-5
EXPORT_TOL = TOL["casadi_vs_torch"]


@pytest.fixture(autouse=True)
def _few_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _model(spec, seed=0, solver="fixed_adams", hidden=(16, 16), time_input=True, pps=3):
    model = HybridModel(spec, HybridConfig(hidden=hidden, solver=solver, time_input=time_input), points_per_segment=pps)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.module.residual.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return model


@pytest.mark.parametrize("solver", ["fixed_adams", "rk4", "explicit_adams", "midpoint", "euler"])
def test_naive_export_matches_torch(spec, solver):
    model = _model(spec, solver=solver)
    sym = export_symbolic(model, mode="naive")
    rep = check_export(model, sym, n=2, seed=1)
    assert rep["max_abs_value_diff_m"] < EXPORT_TOL
    assert rep["max_abs_jacobian_diff"] < EXPORT_TOL
    # the residual is not negligible: the hybrid differs from the kinematic model
    q = random_q(spec, np.random.default_rng(2))
    nominal = np.asarray(symbolic_model(spec, 3).backbone(q)).ravel()
    assert np.abs(np.asarray(sym.backbone(q)).ravel() - nominal).max() > 1e-4


def test_export_without_time_input_and_other_robot(any_spec):
    model = _model(any_spec, seed=3, time_input=False, hidden=(8,), pps=2)
    sym = export_symbolic(model)
    rep = check_export(model, sym, n=1, seed=0)
    assert rep["max_abs_value_diff_m"] < EXPORT_TOL and rep["max_abs_jacobian_diff"] < EXPORT_TOL
    assert sym.backbone.size1_out(0) == 3 * any_spec.n_segments * 2
    assert sym.jacobian.size_out(0) == (3 * any_spec.n_segments * 2, any_spec.nq)


def test_export_is_usable_in_a_larger_mx_graph(spec):
    import casadi as ca

    model = _model(spec, hidden=(8,))
    sym = export_symbolic(model)
    q = ca.MX.sym("q", spec.nq)
    pts = sym.backbone_expr(q)  # (m, 3)
    cost = ca.sumsqr(pts[-1, :] - ca.DM([[0.02, 0.0, 0.12]]))
    f = ca.Function("cost", [q], [cost, ca.gradient(cost, q)])
    q0 = random_q(spec, np.random.default_rng(0))
    c, g = f(q0)
    tip = model.backbone(q0)[-1]  # the same sampling (pps 3) as the export
    assert abs(float(c) - float(np.sum((tip - [0.02, 0.0, 0.12]) ** 2))) < 1e-12
    assert np.all(np.isfinite(np.asarray(g)))


def test_masked_models_are_not_exported(spec):
    model = HybridModel(spec, HybridConfig(hidden=(4,), length_batching="masked"))
    with pytest.raises(ValueError, match="length_batching='normalized'"):
        export_symbolic(model)


def test_compiled_l4casadi_export_matches_torch(spec, tmp_path):
    """l4casadi's compiled path (TorchScript model in a generated C++ library, float32)."""
    model = _model(spec, hidden=(8,), pps=2)
    sym = export_symbolic(model, mode="l4casadi", build_dir=tmp_path / "l4c")
    rep = check_export(model, sym, n=1, seed=0)
    assert rep["max_abs_value_diff_m"] < EXPORT_TOL
    assert rep["max_abs_jacobian_diff"] < EXPORT_TOL
    assert list((tmp_path / "l4c").glob("lib*"))  # the library was built where asked


def test_central_jacobian_matches_exact_for_a_smooth_network(spec):
    """The controllers' central differences vs CasADi's exact Jacobian.  With LeakyReLU the hybrid
    model is only piecewise smooth (a kink inside +-eps of a hidden unit changes the difference
    quotient by ~1e-4 relative); with slope 1 (a smooth network) they agree to the FD error."""
    model = HybridModel(spec, HybridConfig(hidden=(16, 16), negative_slope=1.0), points_per_segment=3)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():
        for p in model.module.residual.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    sym = export_symbolic(model)
    q = random_q(spec, np.random.default_rng(3))
    J = np.asarray(sym.jacobian(q))
    assert np.abs(model.jacobian(q) - J).max() < 1e-6 * np.abs(J).max()
