"""The gradient MPC's parametric NLP (CasADi) and its solver, built once per robot, settings and
obstacle structure (see :mod:`cwbc.control.gradient_mpc`).

Shapes: T horizon, nq actuation size, m backbone points, ks spheres, kc capsules.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from ...geometry.symbolic import CasadiMatrix, casadi_capsule_distance, casadi_plane_distance, casadi_sphere_distance
from ...model.symbolic import backbone_expr
from ...robot import RobotSpec
from .config import _MM, OBJ_SCALE, MPCConfig

__all__: list[str] = []


class SymbolicBackbone(Protocol):
    """A CasADi model of the backbone the MPC can plan with (e.g. the learned hybrid exported by
    :func:`cwbc.learn.export.export_symbolic`): ``backbone: q (nq,) -> x (3m,)`` point by point
    and ``jacobian: q -> (3m, nq)``, both ``casadi.Function``."""

    @property
    def backbone(self) -> ca.Function: ...

    @property
    def jacobian(self) -> ca.Function: ...


@dataclass
class _Solver:
    solver: ca.Function
    n_u: int
    n_s: int  # slack variables (0 or T)
    g_block: int  # constraint rows per horizon step
    n_p: int
    layout: dict[str, slice]
    cost_fn: ca.Function  # (z, p) -> unscaled cost
    tip_fn: ca.Function  # (z, p) -> (T, 3) predicted tips


@functools.lru_cache(maxsize=32)
def _build(spec: RobotSpec, cfg: MPCConfig, ks: int, kc: int, sdf: bool) -> _Solver:
    """Build the parametric NLP and its solver for one obstacle structure (cached)."""
    return _build_nlp(spec, cfg, ks, kc, sdf, None)


def _build_nlp(spec: RobotSpec, cfg: MPCConfig, ks: int, kc: int, sdf: bool, model: SymbolicBackbone | None) -> _Solver:
    """The NLP with the closed-form backbone (SX graph), or with ``model.backbone`` (a
    ``casadi.Function q (nq,) -> x (3m,)``, e.g. the exported learned hybrid; MX graph)."""
    T, nq, pps = cfg.horizon, spec.nq, cfg.points_per_segment
    m = spec.n_segments * pps
    SX: Any = ca.SX if model is None else ca.MX  # one code for both graphs (CasADi types them apart)
    layout: dict[str, slice] = {}
    parts: list[CasadiMatrix] = []

    def par(name: str, n: int) -> CasadiMatrix:
        start = sum(p.numel() for p in parts)
        s = SX.sym(name, n)
        parts.append(s)
        layout[name] = slice(start, start + n)
        return s

    def par_matrix(name: str, rows: int, cols: int) -> CasadiMatrix:
        """A (rows, cols) parameter, stored column by column."""
        return ca.reshape(par(name, rows * cols), rows, cols)

    q0 = par("q0", nq)
    tip_ref = par_matrix("tip_ref", 3, T)
    shape_ref = par_matrix("shape_ref", 3 * m, T)
    w = par("w", 7)  # w_tip, w_shape/m, w_u, w_term, w_posture, w_obs, 1/ramp
    M = par_matrix("M", 3, 3)
    ps = par("point_scale", m)
    P = par_matrix("P", nq, nq)
    q_rest = par("q_rest", nq)
    cl = par("clearance", 1)
    if cfg.model == "linear":
        x0 = par("x0", 3 * m)
        J = par_matrix("J", 3 * m, nq)
    if ks:
        sc = par_matrix("sph_c", 3 * ks, T)
        sr = par("sph_r", ks)
    if kc:
        ca_ = par_matrix("cap_a", 3 * kc, T)
        cb_ = par_matrix("cap_b", 3 * kc, T)
        cinv = par_matrix("cap_inv", kc, T)
        cr = par("cap_r", kc)
    if sdf:
        hn = par_matrix("sdf_n", 3 * m, T)  # unit normals per point
        hb = par_matrix("sdf_b", m, T)  # d(xb) - n . xb
    p = ca.vertcat(*parts)

    Z = SX.sym("Z", nq * T)  # mm
    U = ca.reshape(Z, nq, T) / _MM  # metres, one column per step
    has_obs = bool(ks or kc or sdf)
    n_s = T if (has_obs and cfg.obstacle_mode == "soft") else 0
    S = SX.sym("S", n_s)  # mm
    w_tip, w_sh, w_u, w_term, w_post, w_obs, inv_ramp = (w[i] for i in range(7))
    ps3 = ca.reshape(ca.repmat(ps.T, 3, 1), 3 * m, 1)  # per coordinate, point by point

    def step_cost(t: int, ut: CasadiMatrix, u_prev: CasadiMatrix, xt: CasadiMatrix) -> CasadiMatrix:
        """Step t's cost (all terms but the obstacle slack): a convex quadratic in (u, x) (M is
        positive semi-definite, the point scales non-negative)."""
        e = xt[3 * m - 3 :] - tip_ref[:, t]
        eMe = ca.dot(e, M @ e)
        r = xt - shape_ref[:, t]
        du = ut - u_prev
        pr = P @ (ut - q_rest)
        c = w_tip * eMe + w_sh * ca.dot(ps3 * r, r) + w_u * ca.dot(du, du) + w_post * ca.dot(pr, pr)
        return c + w_term * eMe if t == T - 1 else c

    def clearance_rows(t: int, xt: CasadiMatrix) -> CasadiMatrix:
        """Step t's clearance rows, mm: distance - clearance per (point, obstacle), or per
        obstacle the KS soft minimum over the points (without the slack)."""
        per_obs: list[list[CasadiMatrix]] = [[] for _ in range(ks + kc + int(sdf))]  # [obstacle][point]
        for i in range(m):
            x = xt[3 * i : 3 * i + 3]
            for j in range(ks):
                per_obs[j].append(casadi_sphere_distance(x, sc[3 * j : 3 * j + 3, t], sr[j]))
            for j in range(kc):
                a, b = ca_[3 * j : 3 * j + 3, t], cb_[3 * j : 3 * j + 3, t]
                per_obs[ks + j].append(casadi_capsule_distance(x, a, b, cinv[j, t], cr[j]))
            if sdf:
                per_obs[-1].append(casadi_plane_distance(x, hn[3 * i : 3 * i + 3, t], hb[i, t]))
        if cfg.clearance_rows == "ks":
            rows = [_ks_min(ca.vertcat(*d), cfg.ks_rho) for d in per_obs]
        else:
            rows = [per_obs[j][i] for i in range(m) for j in range(len(per_obs))]  # point by point
        return _MM * (ca.vertcat(*rows) - cl)

    cost = 0
    g = []
    tips = []
    xs = []  # the backbone of every step under the model
    q_prev = q0
    for t in range(T):
        ut = U[:, t]
        if cfg.model == "linear":
            xt = x0 + J @ (ut - q0)  # (3m,)
        else:
            xt = ca.reshape(backbone_expr(spec, ut, pps).T, 3 * m, 1) if model is None else model.backbone(ut)
        xs.append(xt)
        tips.append(xt[3 * m - 3 :].T)
        cost += step_cost(t, ut, q_prev, xt)
        q_prev = ut
        if has_obs:
            gt = clearance_rows(t, xt)
            if n_s:
                gt = gt + S[t]
                sm = S[t] / _MM * inv_ramp
                cost += w_obs * (sm + sm * sm)
            g.append(gt)
    z = ca.vertcat(Z, S)
    gg = ca.vertcat(*g) if g else SX(0, 1)
    nlp = {"x": z, "p": p, "f": OBJ_SCALE * cost, "g": gg}
    name = (
        f"cwbc_mpc_{cfg.model}_{cfg.solver}_{ks}_{kc}_{int(sdf)}_{cfg.clearance_rows}_{cfg.hessian.replace('-', '_')}"
    )
    opts = cfg.solver_options()
    if cfg.hessian == "gauss-newton":
        opts["hess_lag"] = _gauss_newton_hessian(
            SX, z, p, gg, U, S, xs, q0, step_cost, n_s, w_obs, inv_ramp, cfg.solver
        )
    solver = ca.nlpsol(name, "ipopt" if cfg.solver == "ipopt" else "sqpmethod", nlp, opts)
    g_block = int(gg.numel()) // T if g else 0
    return _Solver(
        solver=solver,
        n_u=nq * T,
        n_s=n_s,
        g_block=g_block,
        n_p=int(p.numel()),
        layout=layout,
        cost_fn=ca.Function("mpc_cost", [z, p], [cost]),
        tip_fn=ca.Function("mpc_tips", [z, p], [ca.vertcat(*tips)]),
    )


def _gauss_newton_hessian(
    SX: Any,
    z: CasadiMatrix,
    p: CasadiMatrix,
    gg: CasadiMatrix,
    U: CasadiMatrix,
    S: CasadiMatrix,
    xs: list[CasadiMatrix],
    q0: CasadiMatrix,
    step_cost: Any,
    n_s: int,
    w_obs: CasadiMatrix,
    inv_ramp: CasadiMatrix,
    solver: str,
) -> ca.Function:
    """The (generalized) Gauss-Newton Hessian of the Lagrangian, ``lam_f OBJ_SCALE A^T H A``, as
    the ``hess_lag`` function of ``casadi.nlpsol``.

    The objective is a convex quadratic ``c(u, x, s)`` of the actuations, the model's backbones
    ``x_t = x(u_t)`` and the slacks; ``H`` is its (constant, positive semi-definite) Hessian in
    (u, x, s), ``A = d(u, x(u), s) / dz`` the Jacobian of the inner map.  Dropped: the model's
    curvature weighted by the residuals, and the constraints' curvature (``lam_g`` is unused):
    the Hessian is positive semi-definite, so every QP (SQP) is convex and IPOPT needs no
    inertia correction.  With the linear model the objective part is exact.  IPOPT takes the
    upper triangle, ``sqpmethod`` the full matrix."""
    T = len(xs)
    X = [SX.sym(f"X{t}", xt.numel()) for t, xt in enumerate(xs)]  # the backbones as free variables
    c = 0
    u_prev = q0
    for t in range(T):
        c += step_cost(t, U[:, t], u_prev, X[t])
        u_prev = U[:, t]
    if n_s:
        sm = S / _MM * inv_ramp
        c += w_obs * ca.sum1(sm + sm * sm)
    v = ca.vertcat(z, *X)
    lam_f = SX.sym("lam_f")
    lam_g = SX.sym("lam_g", gg.numel())
    H = ca.hessian(OBJ_SCALE * c, v)[0]  # constant in v (c is quadratic), depends on p only
    A = ca.jacobian(ca.vertcat(z, *xs), z)
    H_gn = A.T @ (H @ A)
    out = lam_f * (ca.triu(H_gn) if solver == "ipopt" else H_gn)
    return ca.Function("nlp_hess_l", [z, p, lam_f, lam_g], [out], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])


def _ks_min(d: CasadiMatrix, rho: float) -> CasadiMatrix:
    """Kreisselmeier-Steinhauser soft minimum of the entries of ``d`` (n, 1), m: a smooth lower
    bound of ``min(d)`` within ``log(n) / rho`` of it.  Shifted by the minimum so the exponentials
    neither overflow nor underflow; the shift's derivative cancels exactly (the softmax weights
    sum to one), so gradient and Hessian are those of the unshifted form."""
    dmin = ca.mmin(d)
    return dmin - ca.log(ca.sum1(ca.exp(-rho * (d - dmin)))) / rho


def _shift(v: np.ndarray, block: int) -> np.ndarray:
    """Shift a per-step vector (T blocks of ``block`` entries) one block forward, repeating the last."""
    if block == 0 or v.size == 0:
        return v.copy()
    b = v.reshape(-1, block)
    out = np.empty_like(b)
    out[:-1] = b[1:]
    out[-1] = b[-1]
    return out.reshape(-1)
