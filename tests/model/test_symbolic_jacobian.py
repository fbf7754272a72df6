"""CasADi symbolic model vs numpy; central vs exact Jacobians; compiled model."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import cwbc
from cwbc.model.jacobian import central_jacobian, exact_jacobian
from cwbc.model.symbolic import backbone_expr, compile_model, evaluate, symbolic_model

from ..conftest import TOL, random_q


def test_numpy_and_casadi_backbone_agree(any_spec, rng):
    q = random_q(any_spec, rng, (40,))
    q[0] = 0.0  # straight robot: the series branch
    q[1, 1::3] = 1e-7  # nearly straight
    model = symbolic_model(any_spec, 10)
    x = evaluate(model.backbone, any_spec, q)  # (40, 3m, 1)
    pts = x.reshape(40, -1, 3)
    assert np.abs(pts - cwbc.backbone(any_spec, q, 10)).max() < TOL["numpy_vs_casadi_m"]


def test_backbone_expr_works_with_mx(spec, rng):
    q = ca.MX.sym("q", spec.nq)
    f = ca.Function("f", [q], [backbone_expr(spec, q, 3)])
    qv = random_q(spec, rng)
    np.testing.assert_allclose(np.asarray(f(qv)), cwbc.backbone(spec, qv, 3), atol=TOL["numpy_vs_casadi_m"])
    with pytest.raises(ValueError, match="9 entries"):
        backbone_expr(spec, ca.MX.sym("q", 4), 3)


def test_jacobian_shapes_and_row_order(spec, rng):
    q = random_q(spec, rng, (2, 3))
    for method in ("central", "exact"):
        J = cwbc.jacobian(spec, q, 10, method=method)
        assert J.shape == (2, 3, 90, 9)
    # row 3*k + a is the derivative of coordinate a of point k
    J = cwbc.jacobian(spec, q[0, 0], 10, method="exact")
    eps = 1e-7
    e = np.zeros(9)
    e[4] = eps
    fd = (cwbc.backbone(spec, q[0, 0] + e) - cwbc.backbone(spec, q[0, 0] - e)) / (2 * eps)
    np.testing.assert_allclose(J[:, 4].reshape(30, 3), fd, rtol=1e-5, atol=1e-7)


def test_central_matches_exact(any_spec, rng):
    q = random_q(any_spec, rng, (60,))
    q[0] = 0.0
    Jc = central_jacobian(any_spec, q, 10)
    Je = exact_jacobian(any_spec, q, 10)
    rel = np.linalg.norm(Jc - Je, axis=(-2, -1)) / np.linalg.norm(Je, axis=(-2, -1))
    assert rel.max() < TOL["jac_central_vs_exact_rel"], rel.max()
    assert np.all(np.isfinite(Je))


def test_jacobian_at_straight_robot_is_analytic(spec):
    # at q = 0 bending segment i by c1 moves the tip along x by (l_i / 2 + distal length) / d
    J = exact_jacobian(spec, spec.zero(), 10)
    tip_rows = J[-3:]
    l, d = 0.05, 0.0075
    np.testing.assert_allclose(tip_rows[0, 1::3], [(l / 2 + 2 * l) / d, (l / 2 + l) / d, (l / 2) / d], rtol=1e-12)
    np.testing.assert_allclose(tip_rows[1, 2::3], tip_rows[0, 1::3], rtol=1e-12)
    np.testing.assert_allclose(tip_rows[2, 0::3], [1, 1, 1], rtol=1e-12)  # extension moves the tip up


def test_compiled_model_matches(spec, rng, tmp_path):
    model = compile_model(spec, 5, build_dir=tmp_path)
    libs = list(tmp_path.glob("*.so"))
    assert len(libs) == 1
    q = random_q(spec, rng, (7,))
    ref = symbolic_model(spec, 5)
    np.testing.assert_allclose(evaluate(model.jacobian, spec, q), evaluate(ref.jacobian, spec, q), atol=1e-12)
    np.testing.assert_allclose(
        evaluate(model.backbone, spec, q).reshape(7, 15, 3), cwbc.backbone(spec, q, 5), atol=1e-12
    )
    compile_model(spec, 5, build_dir=tmp_path)  # cached: nothing new is built
    assert sorted(tmp_path.glob("*.so")) == libs


def test_symbolic_model_is_cached(spec):
    assert symbolic_model(spec, 10) is symbolic_model(spec, 10)


@pytest.mark.parametrize("method", ["central", "exact"])
def test_jacobian_bad_input(spec, method):
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 9\)"):
        cwbc.jacobian(spec, np.zeros(3), method=method)
    with pytest.raises(ValueError, match="NaN"):
        cwbc.jacobian(spec, np.full(9, np.nan), method=method)


def test_jacobian_bad_method_and_eps(spec):
    with pytest.raises(ValueError, match="method"):
        cwbc.jacobian(spec, spec.zero(), method="forward")
    with pytest.raises(ValueError, match="eps"):
        cwbc.jacobian(spec, spec.zero(), eps=0.0)
