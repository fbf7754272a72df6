"""A :class:`~cwbc.learn.fast.FastHybrid` seen as CasADi functions, for the gradient MPC's
first-order model.

With ``MPCConfig(model="linear")`` the gradient MPC needs its model only outside the NLP: the
backbone ``x0`` and the Jacobian ``J`` at the current actuation enter as parameters.  The
CasADi export of the learned hybrid (:func:`cwbc.learn.export.export_symbolic`) computes them by
interpreting a large expression graph (about 0.2 s per step for the Jacobian here);
:func:`linearization_functions` gives the same two functions, ``backbone: q -> x (3m,)`` and
``jacobian: q -> J (3m, nq)``, as ``casadi.Callback``s that call the compiled evaluator (the same
maths: backbones equal the torch model's to 1e-16 m).  They have no derivatives of their own, so
they serve the linear model only; the nonlinear MPC, which differentiates the model inside the
NLP, keeps the export.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from .fast import FastHybrid

__all__ = ["FastLinearization", "linearization_functions"]


class _Eval(ca.Callback):
    """``q (nq,) -> fn(q)`` as a CasADi function without derivatives."""

    def __init__(self, name: str, fn: Any, nq: int, shape: tuple[int, int]) -> None:
        ca.Callback.__init__(self)
        self._fn = fn
        self._nq = nq
        self._shape = shape
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> Any:
        return ca.Sparsity.dense(self._nq, 1)

    def get_sparsity_out(self, i: int) -> Any:
        return ca.Sparsity.dense(*self._shape)

    def eval(self, args: Sequence[Any]) -> list[Any]:
        q = np.asarray(args[0], dtype=float).reshape(-1)
        return [ca.DM(np.asarray(self._fn(q), dtype=float).reshape(self._shape))]


class FastLinearization:
    """The two functions the linear gradient MPC needs (``backbone``, ``jacobian``), as
    :class:`casadi.Function` objects backed by a :class:`FastHybrid` at ``points_per_segment``."""

    def __init__(self, model: FastHybrid, points_per_segment: int) -> None:
        pps = int(points_per_segment)
        nq = model.nq
        m = model.spec.n_segments * pps
        self.model = model
        self.nq, self.m, self.mode = nq, m, "fast"
        self.backbone = _Eval("cwbc_fast_backbone", lambda q: model.backbone(q, pps).reshape(-1), nq, (3 * m, 1))
        self.jacobian = _Eval("cwbc_fast_jacobian", lambda q: model.jacobian(q, pps), nq, (3 * m, nq))


def linearization_functions(model: FastHybrid, points_per_segment: int) -> FastLinearization:
    """``backbone`` and ``jacobian`` of ``model`` as CasADi functions (module docstring)."""
    return FastLinearization(model, points_per_segment)
