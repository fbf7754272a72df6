"""The trained hybrid model inside CasADi: the residual ``f_theta`` through l4casadi, the
integration replicated step by step, so the symbolic hybrid backbone and its exact Jacobian are
``casadi.Function`` objects (MX) usable by the gradient MPC.

Two ways to put ``f_theta`` into the graph (``mode``):

* ``"naive"`` (default): an :class:`l4casadi.naive.NaiveL4CasADiModule` whose ``cs_forward``
  rebuilds the MLP from the trained weights as CasADi operations (matrix products, LeakyReLU
  as ``fmax(x, slope x)``, ``tanh``); passed through ``l4casadi.L4CasADi``, which uses it as is.
  No compiler, no libtorch at run time, exact CasADi derivatives; the fast choice for an MLP
  this small.
* ``"l4casadi"``: l4casadi's compiled path: the TorchScript-traced torch module in a generated
  C++ library (``build_dir``, one unique ``name`` per model) called as a CasADi external, with
  the Jacobian traced by torch.  Its build takes tens of seconds and needs a C++ compiler.

The integration in CasADi is the one of :class:`~cwbc.learn.anode.HybridBackbone` with
``length_batching="normalized"`` (the step count per point is fixed by the robot, so it is the
same for every ``q``): torchdiffeq's 3/8-rule RK4, midpoint, Euler, and its fixed-grid Adams
(RK4 for the first two steps of a segment, then AB of order ``min(history, max_order - 1)`` with
the AM corrector applied once), with torchdiffeq's own coefficient tables.  ``"masked"``
models change their step count with ``q`` and are refused with a clear error.

Shapes: the exported functions take one ``q (nq,)`` and return ``x (3m,)`` (points flattened
point by point, as :func:`cwbc.model.symbolic.symbolic_model`) and ``J (3m, nq)``.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch

from .grid import integrate_unit_grid
from .hybrid import HybridModel

__all__ = ["SymbolicHybrid", "export_symbolic", "residual_casadi", "check_export", "EXPORT_MODES"]

EXPORT_MODES = ("naive", "l4casadi")
_counter = itertools.count()


@dataclass(frozen=True)
class SymbolicHybrid:
    """CasADi functions of a trained hybrid model at one sampling.

    backbone : casadi.Function ``q (nq,) -> x (3m,)`` (point by point)
    jacobian : casadi.Function ``q (nq,) -> J (3m, nq)`` (exact, by CasADi AD)
    nq, m : int; mode : "naive" | "l4casadi"; residual : the l4casadi object holding ``f_theta``
    """

    backbone: ca.Function
    jacobian: ca.Function
    nq: int
    m: int
    mode: str
    residual: Any

    def backbone_expr(self, q: Any) -> Any:
        """The backbone ``(m, 3)`` as an expression of an MX ``q`` (nq entries), for larger graphs."""
        return ca.reshape(self.backbone(q), 3, self.m).T


def _naive_module(model: HybridModel) -> Any:
    """The residual MLP as an l4casadi naive module (pure CasADi graph of the weights); l4casadi
    has no type stubs, hence its objects are typed ``Any`` here."""
    from l4casadi.naive import NaiveL4CasADiModule

    res = model.module.residual
    if res is None:
        raise ValueError("the model has no residual network")
    linears = [m for m in res.net if isinstance(m, torch.nn.Linear)]
    weights = [
        (ca.DM(l.weight.detach().double().numpy().T), ca.DM(l.bias.detach().double().numpy()[None, :])) for l in linears
    ]
    in_scale = ca.DM(res.in_scale.detach().double().numpy())
    out_scale = ca.DM(res.out_scale.detach().double().numpy())
    slope = float(model.config.negative_slope)
    torch_module = res

    class NaiveResidual(NaiveL4CasADiModule):  # type: ignore[misc]  # l4casadi: no stubs
        def forward(self, x: torch.Tensor) -> torch.Tensor:  # torch path (not used by the export)
            out: torch.Tensor = torch_module(x)
            return out

        def cs_forward(self, x: Any) -> Any:  # x: a CasADi MX (1, n_in)
            h = x * ca.repmat(in_scale, x.shape[0], 1)
            for k, (W, b) in enumerate(weights):
                h = ca.mtimes(h, W) + ca.repmat(b, h.shape[0], 1)
                if k < len(weights) - 1:
                    h = ca.fmax(h, slope * h)
            return ca.tanh(h) * ca.repmat(out_scale, h.shape[0], 1)

    return NaiveResidual()


def residual_casadi(
    model: HybridModel, mode: str = "naive", build_dir: str | os.PathLike[str] | None = None, name: str | None = None
) -> Any:
    """``f_theta`` as an ``l4casadi.L4CasADi`` object: call it on an MX of shape ``(1, n_in)``
    (2-D, batch-first, as l4casadi requires) to get ``(1, D)``.

    ``build_dir`` (``"l4casadi"`` mode): where the C++ library is generated and compiled
    (default ``$CWBC_BUILD_DIR/l4casadi`` or ``~/.cache/cwbc/l4casadi``); ``name`` must be unique
    per model (default: one derived from the process id and a counter).
    """
    import l4casadi as l4c

    if mode not in EXPORT_MODES:
        raise ValueError(f"mode must be one of {EXPORT_MODES}, got {mode!r}")
    name = name or f"cwbc_residual_{os.getpid()}_{next(_counter)}"
    if mode == "naive":
        return l4c.L4CasADi(_naive_module(model), name=name)

    if build_dir is None:
        from ..model.symbolic import default_build_dir

        build_dir = default_build_dir().parent / "l4casadi"
    Path(build_dir).mkdir(parents=True, exist_ok=True)
    res = model.module.residual
    # l4casadi traces and runs the module in float32; a float32 copy keeps the original intact
    import copy

    module = copy.deepcopy(res).float().eval()  # type: ignore[union-attr]  # a HybridModel always has one
    return l4c.L4CasADi(module, name=name, build_dir=str(build_dir), generate_jac_jac=False, generate_jac_adj1=False)


def _hat(u: Any) -> Any:
    return ca.vertcat(
        ca.horzcat(0, -u[2], u[1]),
        ca.horzcat(u[2], 0, -u[0]),
        ca.horzcat(-u[1], u[0], 0),
    )


def export_symbolic(
    model: HybridModel,
    points_per_segment: int | None = None,
    mode: str = "naive",
    build_dir: str | os.PathLike[str] | None = None,
    name: str | None = None,
) -> SymbolicHybrid:
    """Build the hybrid backbone ``q -> x (3m,)`` and its exact Jacobian as MX ``casadi.Function``s.

    Raises ``ValueError`` for a model with ``length_batching="masked"`` (its step count is a
    discontinuous function of ``q``).
    """
    cfg = model.config
    if cfg.length_batching != "normalized":
        raise ValueError(
            "only models with length_batching='normalized' can be exported: with 'masked' the number of "
            "integration steps changes with q, which a fixed CasADi graph cannot express"
        )
    pps = model._pps(points_per_segment)
    spec = model.spec
    module = model.module
    res_obj = residual_casadi(model, mode=mode, build_dir=build_dir, name=name)
    nq = spec.nq
    if mode == "naive":
        # one Function node per residual call keeps the graph (and generated code) small
        X = ca.MX.sym("x", 1, module.n_in)
        res: Any = ca.Function(f"{res_obj.name}_fn", [X], [res_obj(X)])
    else:
        res = res_obj
    q = ca.MX.sym("q", nq)
    q_mid = module.q_mid.numpy()
    q_half = module.q_half.numpy()
    a0 = (q - ca.DM(q_mid)) / ca.DM(q_half)
    z = ca.vertcat(ca.DM.zeros(3, 1), ca.reshape(ca.DM.eye(3), 9, 1), a0)
    s0: Any = 0
    rows = []
    for i, seg in enumerate(spec.segments):
        l = seg.l0 + q[3 * i]
        u = ca.vertcat(-q[3 * i + 2] / (l * seg.d), q[3 * i + 1] / (l * seg.d), 0)
        U = _hat(u)
        k = module.fixed_steps_per_point(i, pps)
        n = pps * k
        h = l / (pps * k)

        def rhs(tau: float, zz: Any, U: Any = U, h: Any = h, s0: Any = s0) -> Any:
            R = ca.reshape(zz[3:12], 3, 3).T  # row-major storage
            dz = ca.vertcat(R[:, 2], ca.reshape((R @ U).T, 9, 1), ca.MX.zeros(nq, 1))
            if cfg.time_input:
                s = s0 + h * tau
                inp = ca.horzcat(zz.T, s)
            else:
                inp = zz.T
            dz = dz + res(inp).T
            return dz * h

        ys = integrate_unit_grid(cfg.solver, cfg.max_order, rhs, z, n)
        for j in range(1, pps + 1):
            rows.append(ys[j * k][:3])
        z = ys[n]
        s0 = s0 + l
    x = ca.vertcat(*rows)
    fb = ca.Function("cwbc_hybrid_backbone", [q], [x], ["q"], ["x"])
    qj = ca.MX.sym("q", nq)
    fj = ca.Function("cwbc_hybrid_backbone_jac", [qj], [ca.jacobian(fb(qj), qj)], ["q"], ["J"])
    return SymbolicHybrid(backbone=fb, jacobian=fj, nq=nq, m=spec.n_segments * pps, mode=mode, residual=res_obj)


def check_export(model: HybridModel, sym: SymbolicHybrid, n: int = 5, seed: int = 0) -> dict[str, Any]:
    """Largest differences between CasADi and torch at ``n`` random ``q`` in the limits:
    backbone values (m) and Jacobians (torch autograd vs CasADi AD; and the torch central
    differences used by the controllers)."""
    rng = np.random.default_rng(seed)
    spec = model.spec
    pps = sym.m // spec.n_segments
    qs = rng.uniform(spec.q_min, spec.q_max, size=(n, spec.nq))
    dv = dj = djc = 0.0
    for qi in qs:
        x_ca = np.asarray(sym.backbone(qi)).ravel()
        x_t = model.backbone(qi, pps).ravel()
        J_ca = np.asarray(sym.jacobian(qi))
        J_t = model.autograd_jacobian(qi, pps)
        J_c = model.jacobian(qi, pps)
        dv = max(dv, float(np.abs(x_ca - x_t).max()))
        dj = max(dj, float(np.abs(J_ca - J_t).max()))
        djc = max(djc, float(np.abs(J_ca - J_c).max()))
    return {
        "n": int(n),
        "mode": sym.mode,
        "max_abs_value_diff_m": dv,
        "max_abs_jacobian_diff": dj,
        "max_abs_jacobian_diff_vs_central": djc,
    }
