"""Gradient-based whole-body MPC: the MPPI objective as a CasADi NLP, solved by IPOPT or SQP.

Shapes: T horizon, nq actuation size, m backbone points, ks spheres, kc capsules.

**Problem.**  The decision variable is the actuation sequence ``U = (q_0 .. q_{T-1})`` (T, nq)
-- with the quasi-static model the actuation is the state, so there are no dynamics
constraints, only bounds (the robot's limits, the run-time bounds of :meth:`GradientMPC.set_bounds`
and an optional trust region ``|q_t - q| <= (t + 1) max_step``).  The objective is the one of
:func:`cwbc.control.costs.horizon_cost` (tip, shape, smoothness, terminal, posture; with the
optional ``tip_metric`` and ``segment_shape_scale``), term by term, except the obstacle term:
the MPPI barrier is a step function (no gradient), so here clearance is a smooth constraint on
the signed distance of *every* backbone point at every step,

    d(x_{t,i}, O_t) >= clearance + clearance_margin - s_t,     s_t >= 0,

with a slack ``s_t`` per step priced ``w_obs (s_t / ramp + (s_t / ramp)^2)`` -- the linear
ramp of the MPPI barrier, an exact L1 penalty: when the clearance can be kept the slack is
zero ("soft", default); ``obstacle_mode="hard"`` drops the slack (infeasible when an obstacle
sweeps over the robot).  Sphere and capsule distances are written in CasADi (parameters: their
positions at every horizon step); an :class:`~cwbc.control.obstacles.SDFObstacle` (any numpy
signed-distance function) is linearized each step at the warm-start backbone: the constraint
becomes ``d(xb) + n . (x - xb) >= clearance`` with ``n`` its central-difference gradient.

**Models.**  ``model="nonlinear"``: the exact closed-form backbone of every step
(:func:`cwbc.model.symbolic.backbone_expr`), exact Hessian of the Lagrangian.
``model="linear"``: the first-order model MPPI uses, ``x_t = x0 + J (q_t - q)`` with the exact
Jacobian at the current actuation (parameters of the NLP); without obstacles this is a convex
QP, and a trust region (``max_step``, default 2 mm with this model as in MPPI) keeps the
prediction honest.  ``GradientMPC(..., model=sym)`` replaces the closed form by any CasADi
backbone function, e.g. the learned hybrid from :func:`cwbc.learn.export.export_symbolic`
(measured with an exported, untrained hybrid: 1.7 ms median solve with the linear model,
67 ms with the nonlinear one -- the integrated ODE graph is large).

**Built once.**  Every solver is built at the first step that needs it and cached (per robot,
settings and obstacle structure (ks, kc, sdf)), with everything that changes between steps as
parameters: current actuation, references, weights (so :meth:`set_weights` does not rebuild),
tip metric, posture projector, obstacle positions.  The variables are scaled to millimetres and
the objective by :data:`OBJ_SCALE` so that IPOPT's absolute tolerances and bound pushes mean
something (cable ranges are +-15 mm); IPOPT's own gradient scaling is off.

**Warm start.**  Each step starts from the previous solution shifted by one step (last entry
repeated), primal and dual (bound multipliers and constraint multipliers shifted block by block),
with IPOPT's ``warm_start_init_point``.  :meth:`GradientMPC.step` also takes ``guess=`` (T, nq),
a primal start from elsewhere (the MPPI plan, see :class:`MPCFromMPPI`).

**Warm starts between the two controllers** (the issue's ``mppi+mpc`` and ``mpc<-mppi``):
:class:`MPPIFromMPC` runs the MPC first and seeds the MPPI nominal sequence with its plan, MPPI
returns the command; :class:`MPCFromMPPI` runs MPPI first and starts the MPC from its plan, the
MPC returns the command.  ``benchmarks/bench_mpc.py`` measures both.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from .._checks import check_int, check_number, config_from_dict

from ..model.kinematics import backbone, check_points_per_segment
from ..model.symbolic import backbone_expr, symbolic_model
from ..robot import RobotSpec
from .costs import CostWeights, tip_nullspace_projector, validate_shape_ref, validate_tip_ref
from .obstacles import ObstacleSet, SDFObstacle, as_obstacle_set

__all__ = [
    "MPCConfig",
    "GradientMPC",
    "MPCStepInfo",
    "MPCFromMPPI",
    "MPPIFromMPC",
    "MPC_MODELS",
    "MPC_SOLVERS",
    "OBSTACLE_MODES",
    "OBJ_SCALE",
    "SUCCESS_STATUSES",
]

MPC_MODELS = ("nonlinear", "linear")
MPC_SOLVERS = ("ipopt", "sqp")
OBSTACLE_MODES = ("soft", "hard")
#: The NLP objective is the cost times this factor (variables in mm, see the module docstring).
OBJ_SCALE = 100.0
_MM = 1e3  # decision variables in millimetres
#: Solver return statuses counted as converged.
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVED")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`GradientMPC` (validated at construction).

    Parameters
    ----------
    horizon : int
        T (paper: 10).
    dt : float
        Control period the references are sampled at, s (documentation for the runner, as in
        :class:`~cwbc.control.MPPIConfig`).
    model : "nonlinear" | "linear"
        Exact symbolic backbone, or the Jacobian-linear model MPPI uses.
    solver : "ipopt" | "sqp"
        IPOPT (interior point, exact Hessian, MUMPS), or CasADi's ``sqpmethod`` with the
        ``qrqp`` QP solver (exact Hessian, no convexification: CasADi 3.8's ``regularize``
        stalled on the convex linear-model QP and ``eigen-clip`` crashed its statistics; a
        non-convex QP is reported as a failed status; at most 200 qrqp iterations per QP).
        Measured (benchmarks/bench_mpc.py): SQP is the fastest option with the linear model
        without obstacles (one iteration, the problem is a convex QP, < 1 ms); with the
        nonlinear model on a moving reference it mostly fails (``Search_Direction_Becomes_Too_Small``:
        the exact Hessian is indefinite), and with clearance constraints it is slow (qrqp's
        active set on ~600 rows; osqp failed too).  Use IPOPT with the nonlinear model and with
        obstacles.
    points_per_segment : int
        Backbone points per segment in the cost and the clearance constraints.
    max_iter : int
        Iteration limit per solve.
    tol : float
        Convergence tolerance (IPOPT ``tol``; SQP ``tol_du`` and ``tol_pr``), on the scaled
        problem.
    obstacle_mode : "soft" | "hard"
        Clearance as a constraint with an L1/L2-priced slack per step (always feasible), or as
        a hard constraint.
    max_step : float, None or "auto"
        Trust region, m: step t stays within ``(t + 1) max_step`` of the current actuation.
        "auto": 2e-3 with the linear model (as MPPI), none with the nonlinear one.
    warm_start : bool
        Start every solve from the shifted previous primal and dual solution (and IPOPT's
        ``warm_start_init_point``); False starts from "hold q" with zero multipliers.
    mu_init : float
        IPOPT's initial barrier parameter (small because the starts are warm; 0.1 is IPOPT's
        cold default).
    seed : int
        Accepted for interface compatibility with the seeded controllers (the solver is
        deterministic).
    """

    horizon: int = 10
    dt: float = 0.05
    model: str = "nonlinear"
    solver: str = "ipopt"
    points_per_segment: int = 10
    max_iter: int = 100
    tol: float = 1e-8
    obstacle_mode: str = "soft"
    max_step: Any = "auto"
    warm_start: bool = True
    mu_init: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizon", check_int(self.horizon, "horizon"))
        object.__setattr__(self, "dt", check_number(self.dt, "dt", strict=True))
        if self.model not in MPC_MODELS:
            raise ValueError(f"model must be one of {MPC_MODELS}, got {self.model!r}")
        if self.solver not in MPC_SOLVERS:
            raise ValueError(f"solver must be one of {MPC_SOLVERS}, got {self.solver!r}")
        object.__setattr__(self, "points_per_segment", check_points_per_segment(self.points_per_segment))
        object.__setattr__(self, "max_iter", check_int(self.max_iter, "max_iter"))
        object.__setattr__(self, "tol", check_number(self.tol, "tol", strict=True))
        if self.obstacle_mode not in OBSTACLE_MODES:
            raise ValueError(f"obstacle_mode must be one of {OBSTACLE_MODES}, got {self.obstacle_mode!r}")
        ms = self.max_step
        if isinstance(ms, str):
            if ms != "auto":
                raise ValueError(f"max_step must be a positive number of metres, None or 'auto', got {ms!r}")
        elif ms is not None:
            v = float(ms) if not isinstance(ms, bool) and isinstance(ms, (int, float)) else None
            if v is None:
                raise ValueError(f"max_step must be a positive number of metres, None or 'auto', got {ms!r}")
            object.__setattr__(self, "max_step", None if v == math.inf else check_number(v, "max_step", strict=True))
        if not isinstance(self.warm_start, (bool, np.bool_)):
            raise ValueError(f"warm_start must be true or false, got {self.warm_start!r}")
        object.__setattr__(self, "mu_init", check_number(self.mu_init, "mu_init", strict=True))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def trust_region(self) -> float | None:
        """``max_step`` resolved ("auto" -> 2e-3 m for the linear model, None for the nonlinear)."""
        if self.max_step == "auto":
            return 2e-3 if self.model == "linear" else None
        return self.max_step

    def replace(self, **changes: Any) -> "MPCConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["max_step"] is None:
            d["max_step"] = math.inf
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "MPCConfig":
        return config_from_dict(cls, data, "MPC")

    def solver_options(self) -> dict[str, Any]:
        """The options handed to ``casadi.nlpsol`` (reported with the timings)."""
        if self.solver == "ipopt":
            opts: dict[str, Any] = {
                "print_time": False,
                "error_on_fail": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": self.max_iter,
                "ipopt.tol": self.tol,
                "ipopt.acceptable_tol": 1e-6,
                "ipopt.nlp_scaling_method": "none",
                "ipopt.mu_init": self.mu_init,
                "ipopt.linear_solver": "mumps",
            }
            if self.warm_start:
                opts.update({
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-9,
                    "ipopt.warm_start_bound_frac": 1e-9,
                    "ipopt.warm_start_slack_bound_push": 1e-9,
                    "ipopt.warm_start_slack_bound_frac": 1e-9,
                    "ipopt.warm_start_mult_bound_push": 1e-9,
                })
            return opts
        qp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
                   "max_iter": 200}
        return {
            "qpsol": "qrqp",
            "qpsol_options": qp_opts,
            "hessian_approximation": "exact",
            "max_iter": self.max_iter,
            "tol_du": self.tol,
            "tol_pr": self.tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }


@dataclass(frozen=True)
class MPCStepInfo:
    """Diagnostics of the last :meth:`GradientMPC.step`.

    status : solver return status; success : it counts as converged (:data:`SUCCESS_STATUSES`);
    iterations; cost : the objective (unscaled, same units as :func:`horizon_cost`) at the
    solution; t_step_s : the whole step; t_solve_s : the solver call; max_slack_m : largest
    clearance slack (0 when the clearance holds or there is no obstacle); predicted_tip (T, 3)
    along the new plan under the model; fallback : the solver returned no usable point and
    the shifted previous plan was used.
    """

    status: str
    success: bool
    iterations: int
    cost: float
    t_step_s: float
    t_solve_s: float
    max_slack_m: float
    predicted_tip: np.ndarray
    fallback: bool = False


# ------------------------------------------------------------------------------ the NLP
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


def _sphere_dist(x: Any, c: Any, r: Any) -> Any:
    d = x - c
    return ca.sqrt(ca.dot(d, d) + 1e-18) - r


def _capsule_dist(x: Any, a: Any, b: Any, inv_l2: Any, r: Any) -> Any:
    ab = b - a
    t = ca.fmin(ca.fmax(ca.dot(x - a, ab) * inv_l2, 0.0), 1.0)
    d = x - a - t * ab
    return ca.sqrt(ca.dot(d, d) + 1e-18) - r


@functools.lru_cache(maxsize=32)
def _build(spec: RobotSpec, cfg: MPCConfig, ks: int, kc: int, sdf: bool) -> _Solver:
    """Build the parametric NLP and its solver for one obstacle structure (cached)."""
    return _build_nlp(spec, cfg, ks, kc, sdf, None)


def _build_nlp(spec: RobotSpec, cfg: MPCConfig, ks: int, kc: int, sdf: bool, model: Any) -> _Solver:
    """The NLP with the closed-form backbone (SX graph), or with ``model.backbone`` (a
    ``casadi.Function q (nq,) -> x (3m,)``, e.g. the exported learned hybrid; MX graph)."""
    T, nq, pps = cfg.horizon, spec.nq, cfg.points_per_segment
    m = spec.n_segments * pps
    SX = ca.SX if model is None else ca.MX
    layout: dict[str, slice] = {}
    parts: list[Any] = []

    def par(name: str, n: int) -> Any:
        start = sum(p.numel() for p in parts)
        s = SX.sym(name, n)
        parts.append(s)
        layout[name] = slice(start, start + n)
        return s

    q0 = par("q0", nq)
    tip_ref = ca.reshape(par("tip_ref", 3 * T), 3, T)
    shape_ref = ca.reshape(par("shape_ref", 3 * m * T), 3 * m, T)
    w = par("w", 7)  # w_tip, w_shape/m, w_u, w_term, w_posture, w_obs, 1/ramp
    M = ca.reshape(par("M", 9), 3, 3)
    ps = par("point_scale", m)
    P = ca.reshape(par("P", nq * nq), nq, nq)
    q_rest = par("q_rest", nq)
    cl = par("clearance", 1)
    if cfg.model == "linear":
        x0 = par("x0", 3 * m)
        J = ca.reshape(par("J", 3 * m * nq), 3 * m, nq)
    if ks:
        sc = ca.reshape(par("sph_c", 3 * ks * T), 3 * ks, T)
        sr = par("sph_r", ks)
    if kc:
        ca_ = ca.reshape(par("cap_a", 3 * kc * T), 3 * kc, T)
        cb_ = ca.reshape(par("cap_b", 3 * kc * T), 3 * kc, T)
        cinv = ca.reshape(par("cap_inv", kc * T), kc, T)
        cr = par("cap_r", kc)
    if sdf:
        hn = ca.reshape(par("sdf_n", 3 * m * T), 3 * m, T)  # unit normals per point
        hb = ca.reshape(par("sdf_b", m * T), m, T)  # d(xb) - n . xb
    p = ca.vertcat(*parts)

    Z = SX.sym("Z", nq * T)  # mm
    U = ca.reshape(Z, nq, T) / _MM  # metres, one column per step
    has_obs = bool(ks or kc or sdf)
    n_s = T if (has_obs and cfg.obstacle_mode == "soft") else 0
    S = SX.sym("S", n_s)  # mm
    w_tip, w_sh, w_u, w_term, w_post, w_obs, inv_ramp = (w[i] for i in range(7))
    ps3 = ca.reshape(ca.repmat(ps.T, 3, 1), 3 * m, 1)  # per coordinate, point by point

    cost = 0
    g = []
    tips = []
    q_prev = q0
    for t in range(T):
        ut = U[:, t]
        if cfg.model == "linear":
            xt = x0 + J @ (ut - q0)  # (3m,)
        else:
            xt = ca.reshape(backbone_expr(spec, ut, pps).T, 3 * m, 1) if model is None else model.backbone(ut)
        tip_t = xt[3 * m - 3 :]
        tips.append(tip_t.T)
        e = tip_t - tip_ref[:, t]
        eMe = ca.dot(e, M @ e)
        r = xt - shape_ref[:, t]
        du = ut - q_prev
        pr = P @ (ut - q_rest)
        cost += w_tip * eMe + w_sh * ca.dot(ps3 * r, r) + w_u * ca.dot(du, du) + w_post * ca.dot(pr, pr)
        if t == T - 1:
            cost += w_term * eMe
        q_prev = ut
        if has_obs:
            pts = [xt[3 * i : 3 * i + 3] for i in range(m)]
            rows = []
            for i, x in enumerate(pts):
                for j in range(ks):
                    rows.append(_sphere_dist(x, sc[3 * j : 3 * j + 3, t], sr[j]))
                for j in range(kc):
                    rows.append(_capsule_dist(x, ca_[3 * j : 3 * j + 3, t], cb_[3 * j : 3 * j + 3, t], cinv[j, t], cr[j]))
                if sdf:
                    rows.append(ca.dot(hn[3 * i : 3 * i + 3, t], x) + hb[i, t])
            gt = _MM * (ca.vertcat(*rows) - cl)
            if n_s:
                gt = gt + S[t]
                sm = S[t] / _MM * inv_ramp
                cost += w_obs * (sm + sm * sm)
            g.append(gt)
    z = ca.vertcat(Z, S)
    gg = ca.vertcat(*g) if g else SX(0, 1)
    nlp = {"x": z, "p": p, "f": OBJ_SCALE * cost, "g": gg}
    name = f"cwbc_mpc_{cfg.model}_{cfg.solver}_{ks}_{kc}_{int(sdf)}"
    solver = ca.nlpsol(name, "ipopt" if cfg.solver == "ipopt" else "sqpmethod", nlp, cfg.solver_options())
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


def _shift(v: np.ndarray, block: int) -> np.ndarray:
    """Shift a per-step vector (T blocks of ``block`` entries) one block forward, repeating the last."""
    if block == 0 or v.size == 0:
        return v.copy()
    b = v.reshape(-1, block)
    out = np.empty_like(b)
    out[:-1] = b[1:]
    out[-1] = b[-1]
    return out.reshape(-1)


class GradientMPC:
    """Shape-aware whole-body MPC solved by gradient-based optimization (CasADi + IPOPT / SQP).

    Parameters
    ----------
    spec : RobotSpec
    config : MPCConfig
    weights : CostWeights
        The same weights as :class:`~cwbc.control.MPPI` (``w_obs`` prices the clearance slack,
        ``obstacle_ramp`` its scale, ``clearance + clearance_margin`` the constraint).
    model : None or an object with ``casadi.Function`` attributes ``backbone: q (nq,) -> x
        (3m,)`` (point by point) and ``jacobian: q -> (3m, nq)``, e.g. the learned hybrid exported
        by :func:`cwbc.learn.export.export_symbolic` (at this controller's points_per_segment):
        it replaces the closed-form backbone in the nonlinear model (MX graph, built per
        controller) and gives x0 and J of the linear model.  None: the closed form (SX, cached).

    Same interface as MPPI: :meth:`step`, :meth:`reset`, :meth:`set_weights`,
    :meth:`set_bounds`, :attr:`last_info`, :attr:`plan`; plus :attr:`status_counts`
    (solver status -> number of steps since construction, failures included).
    """

    def __init__(
        self, spec: RobotSpec, config: MPCConfig | None = None, weights: CostWeights | None = None, model: Any = None
    ):
        if not isinstance(spec, RobotSpec):
            raise ValueError(f"spec must be a RobotSpec, got {type(spec).__name__}")
        config = MPCConfig() if config is None else config
        weights = CostWeights() if weights is None else weights
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        if not isinstance(weights, CostWeights):
            raise ValueError(f"weights must be a CostWeights, got {type(weights).__name__}")
        self.spec = spec
        self.config = config
        self.pps = config.points_per_segment
        self.m = spec.n_segments * self.pps
        weights.point_scale(spec.n_segments, self.pps)
        self._weights = weights
        self._lo = np.array(spec.q_min, dtype=float)
        self._hi = np.array(spec.q_max, dtype=float)
        tr = config.trust_region
        self._reach = None if tr is None else (np.arange(1, config.horizon + 1) * tr)[:, None]
        if model is None:
            self._model = symbolic_model(spec, self.pps)
        else:
            for attr in ("backbone", "jacobian"):
                if not isinstance(getattr(model, attr, None), ca.Function):
                    raise ValueError(
                        f"model must have casadi.Function attributes backbone (q -> x (3m,)) and jacobian; "
                        f"{attr} is missing (e.g. cwbc.learn.export.export_symbolic(...))"
                    )
            if model.backbone.size1_in(0) * model.backbone.size2_in(0) != spec.nq or model.backbone.numel_out(0) != 3 * self.m:
                raise ValueError(
                    f"model.backbone must map q ({spec.nq},) to x ({3 * self.m},) (points_per_segment = {self.pps}), "
                    f"got {model.backbone.numel_in(0)} -> {model.backbone.numel_out(0)}"
                )
            self._model = model
        self._custom = model is not None
        self._solvers: dict[tuple[int, int, bool], _Solver] = {}
        self.status_counts: collections.Counter[str] = collections.Counter()
        self.solve_times: list[float] = []
        self.last_info: MPCStepInfo | None = None
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (primal and dual).  ``seed`` is accepted for interface
        compatibility; the solver is deterministic.  Status counts are kept."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._plan: np.ndarray | None = None
        self._warm: dict[str, Any] | None = None
        self.last_info = None

    def build(self, n_spheres: int = 0, n_capsules: int = 0, sdf: bool = False) -> None:
        """Build (or fetch from the cache) the solver for an obstacle structure ahead of time, so
        the first step with it is not slowed down by the build."""
        self._solver(int(n_spheres), int(n_capsules), bool(sdf))

    def _solver(self, ks: int, kc: int, sdf: bool) -> _Solver:
        if not self._custom:
            return _build(self.spec, self.config, ks, kc, sdf)
        key = (ks, kc, sdf)
        if key not in self._solvers:
            self._solvers[key] = _build_nlp(self.spec, self.config, ks, kc, sdf, self._model)
        return self._solvers[key]

    def _backbones(self, U: np.ndarray) -> np.ndarray:
        """Backbones (..., m, 3) of actuations (..., nq) under the controller's model."""
        if not self._custom:
            return backbone(self.spec, U, self.pps)
        flat = U.reshape(-1, self.spec.nq)
        X = np.asarray(self._model.backbone.map(flat.shape[0])(flat.T)).T  # (n, 3m)
        return X.reshape(U.shape[:-1] + (self.m, 3))

    @property
    def weights(self) -> CostWeights:
        return self._weights

    def set_weights(self, weights: CostWeights | None = None, **changes: Any) -> CostWeights:
        """Replace the weights or change some by name (validated); no rebuild (they are NLP
        parameters).  Returns the weights now in use."""
        if weights is not None and not isinstance(weights, CostWeights):
            raise ValueError(f"weights must be a CostWeights, got {type(weights).__name__}")
        new = weights if weights is not None else self._weights
        if changes:
            new = new.replace(**changes)
        new.point_scale(self.spec.n_segments, self.pps)
        self._weights = new
        return new

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lo.copy(), self._hi.copy()

    def set_bounds(self, q_min: Any = None, q_max: Any = None) -> None:
        """Narrow the actuation bounds at run time (``None`` = the robot's limit); both (nq,),
        inside the hardware limits, ``q_min <= q_max``; otherwise ``ValueError``."""
        spec = self.spec
        lo = spec.q_min.copy() if q_min is None else spec.validate_q(q_min, "q_min").copy()
        hi = spec.q_max.copy() if q_max is None else spec.validate_q(q_max, "q_max").copy()
        if lo.shape != (spec.nq,) or hi.shape != (spec.nq,):
            raise ValueError(f"q_min and q_max must have shape ({spec.nq},), got {lo.shape} and {hi.shape}")
        spec.check(lo, "q_min")
        spec.check(hi, "q_max")
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"q_min[{j}] = {lo[j]:.6g} m is above q_max[{j}] = {hi[j]:.6g} m; need q_min <= q_max")
        self._lo, self._hi = lo, hi
        if self._plan is not None:
            np.clip(self._plan, lo, hi, out=self._plan)

    @property
    def plan(self) -> np.ndarray | None:
        """The current plan (T, nq), a copy (None before the first step)."""
        return None if self._plan is None else self._plan.copy()

    # ------------------------------------------------------------------- step
    def _step_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = self.config.horizon
        lo = np.broadcast_to(self._lo, (T, self.spec.nq))
        hi = np.broadcast_to(self._hi, (T, self.spec.nq))
        if self._reach is None:
            return lo.copy(), hi.copy()
        return np.clip(q - self._reach, lo, hi), np.clip(q + self._reach, lo, hi)

    def _validate(self, q: Any, tip_ref: Any, shape_ref: Any, obstacles: Any):
        spec, T = self.spec, self.config.horizon
        q = spec.validate_q(q, "q")
        if q.shape != (spec.nq,):
            raise ValueError(f"q must have shape ({spec.nq},) (one actuation vector), got {q.shape}")
        q = np.clip(spec.check(q, "q", tol=1e-9), spec.q_min, spec.q_max)
        ref = validate_tip_ref(tip_ref, T)
        sref = validate_shape_ref(shape_ref, T, self.m)
        obs = as_obstacle_set(obstacles)
        if isinstance(obs, ObstacleSet) and obs.batch_shape not in ((), (T,)):
            raise ValueError(
                f"obstacles must be static (batch shape ()) or given per horizon step (batch shape ({T},)), "
                f"got batch shape {obs.batch_shape}"
            )
        return q, ref, sref, obs

    def _params(self, sol: _Solver, q, ref, sref, obs, x_cur, guess) -> np.ndarray:
        spec, T, m, nq = self.spec, self.config.horizon, self.m, self.spec.nq
        w = self._weights
        L = sol.layout
        p = np.zeros(sol.n_p)
        p[L["q0"]] = q
        p[L["tip_ref"]] = ref.reshape(-1)
        if sref is None:
            p[L["shape_ref"]] = np.tile(x_cur.reshape(-1), T)
        else:
            p[L["shape_ref"]] = sref.reshape(-1)
        wp = w.w_posture if sref is None else 0.0
        p[L["w"]] = [w.w_tip, w.w_shape / m, w.w_u, w.w_term, wp, w.w_obs, 1.0 / w.obstacle_ramp]
        Mt = w.tip_matrix()
        p[L["M"]] = (np.eye(3) if Mt is None else Mt).reshape(-1, order="F")
        sc = w.point_scale(spec.n_segments, self.pps)
        p[L["point_scale"]] = 1.0 if sc is None else sc
        J = self._model.jacobian(q).full() if (wp > 0 or self.config.model == "linear") else None
        if wp > 0:
            p[L["P"]] = tip_nullspace_projector(J[-3:]).reshape(-1, order="F")
            p[L["q_rest"]] = 0.5 * (self._lo + self._hi)
        p[L["clearance"]] = w.clearance + w.clearance_margin
        if self.config.model == "linear":
            p[L["x0"]] = x_cur.reshape(-1)
            p[L["J"]] = J.reshape(-1, order="F")
        if isinstance(obs, ObstacleSet):
            if obs.n_spheres:
                c = np.broadcast_to(obs.sphere_centers, (T, obs.n_spheres, 3))
                p[L["sph_c"]] = c.reshape(-1)  # column t = step t, 3 ks entries
                p[L["sph_r"]] = obs.sphere_radii
            if obs.n_capsules:
                a = np.broadcast_to(obs.capsule_a, (T, obs.n_capsules, 3))
                b = np.broadcast_to(obs.capsule_b, (T, obs.n_capsules, 3))
                inv = np.broadcast_to(obs._inv_L2, (T, obs.n_capsules))
                p[L["cap_a"]] = a.reshape(-1)
                p[L["cap_b"]] = b.reshape(-1)
                p[L["cap_inv"]] = inv.reshape(-1)
                p[L["cap_r"]] = obs.capsule_radii
        elif isinstance(obs, SDFObstacle):
            xb = self._backbones(guess)  # (T, m, 3) at the warm start
            h = 1e-6
            steps = np.concatenate([np.eye(3), -np.eye(3)]) * h
            d0 = obs._signed_distance(xb)  # (T, m)
            dd = obs._signed_distance(xb[:, :, None, :] + steps)  # (T, m, 6)
            grad = (dd[..., :3] - dd[..., 3:]) / (2 * h)
            n = grad / np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)
            p[L["sdf_n"]] = n.reshape(-1)
            p[L["sdf_b"]] = (d0 - np.einsum("tmi,tmi->tm", n, xb)).reshape(-1)
        return p

    def step(
        self, q: Any, tip_ref: Any, shape_ref: Any = None, obstacles: Any = None, *, guess: Any = None
    ) -> np.ndarray:
        """One control step; the same arguments as :meth:`cwbc.control.MPPI.step`.

        q (nq,) applied actuation; tip_ref (T, 3) or (3,); shape_ref None, (m, 3) or (T, m, 3);
        obstacles None, Sphere, Capsule, list, ObstacleSet (batch () or (T,)) or SDFObstacle.
        ``guess`` (T, nq), optional: primal start instead of the shifted previous plan (the
        duals are still the shifted previous ones).  Returns q_next (nq,), inside the bounds.
        """
        t_start = time.perf_counter()
        q, ref, sref, obs = self._validate(q, tip_ref, shape_ref, obstacles)
        cfg, spec = self.config, self.spec
        T, nq = cfg.horizon, spec.nq
        lo, hi = self._step_bounds(q)
        ks = obs.n_spheres if isinstance(obs, ObstacleSet) else 0
        kc = obs.n_capsules if isinstance(obs, ObstacleSet) else 0
        sdf = isinstance(obs, SDFObstacle)
        if ks + kc == 0 and not sdf:
            obs = None
        if obs is not None and self._weights.w_obs == 0 and cfg.obstacle_mode == "soft":
            obs, ks, kc, sdf = None, 0, 0, False  # the weights switch obstacles off, as in MPPI
        sol = self._solver(ks, kc, sdf)
        key = (ks, kc, sdf)

        # initial point: guess, or the shifted previous plan, or hold q
        if guess is not None:
            g0 = np.asarray(guess, dtype=float)
            if g0.shape != (T, nq) or not np.all(np.isfinite(g0)):
                raise ValueError(f"guess must be a finite ({T}, {nq}) actuation sequence, got shape {g0.shape}")
            start = np.clip(g0, lo, hi)
        elif cfg.warm_start and self._plan is not None:
            start = np.empty((T, nq))
            start[:-1] = self._plan[1:]
            start[-1] = self._plan[-1]
            np.clip(start, lo, hi, out=start)
        else:
            start = np.clip(np.broadcast_to(q, (T, nq)), lo, hi)
        x_cur = self._backbones(q)
        p = self._params(sol, q, ref, sref, obs, x_cur, start)

        z0 = np.zeros(sol.n_u + sol.n_s)
        z0[: sol.n_u] = start.reshape(-1) * _MM
        lbx = np.concatenate([lo.reshape(-1) * _MM, np.zeros(sol.n_s)])
        ubx = np.concatenate([hi.reshape(-1) * _MM, np.full(sol.n_s, np.inf)])
        n_g = sol.g_block * T
        args: dict[str, Any] = {"x0": z0, "p": p, "lbx": lbx, "ubx": ubx}
        if n_g:
            args["lbg"] = np.zeros(n_g)
            args["ubg"] = np.full(n_g, np.inf)
        warm = self._warm if (cfg.warm_start and self._warm is not None and self._warm["key"] == key) else None
        if warm is not None:
            args["lam_x0"] = np.concatenate([_shift(warm["lam_x"][: sol.n_u], nq), _shift(warm["lam_x"][sol.n_u :], 1)])
            if n_g:
                args["lam_g0"] = _shift(warm["lam_g"], sol.g_block)
            if sol.n_s and guess is None:  # slack: the shifted previous one, at least what the start needs
                z0[sol.n_u :] = _shift(warm["x"][sol.n_u :], 1)
        if sol.n_s:
            z0[sol.n_u :] = np.maximum(z0[sol.n_u :], 0.0)
        t_s = time.perf_counter()
        res = sol.solver(**args)
        t_solve = time.perf_counter() - t_s
        try:
            stats = sol.solver.stats()
        except RuntimeError:  # seen with some sqpmethod failures
            stats = {"return_status": "stats_unavailable", "success": False}
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False)) or status in SUCCESS_STATUSES
        iters = int(stats.get("iter_count", -1))
        z = np.asarray(res["x"]).reshape(-1)
        fallback = not np.all(np.isfinite(z))
        if fallback:
            plan = start
            self._warm = None
        else:
            plan = np.clip(z[: sol.n_u].reshape(T, nq) / _MM, lo, hi)
            self._warm = {
                "key": key,
                "x": z.copy(),
                "lam_x": np.asarray(res["lam_x"]).reshape(-1).copy(),
                "lam_g": np.asarray(res["lam_g"]).reshape(-1).copy(),
            }
        self.status_counts[status] += 1
        self.solve_times.append(t_solve)
        self._plan = plan
        zz = np.concatenate([plan.reshape(-1) * _MM, z[sol.n_u :] if not fallback else np.zeros(sol.n_s)])
        cost = float(sol.cost_fn(zz, p))
        tips = np.asarray(sol.tip_fn(zz, p)).reshape(T, 3)
        max_slack = float(z[sol.n_u :].max() / _MM) if (sol.n_s and not fallback) else 0.0
        self.last_info = MPCStepInfo(
            status=status,
            success=success,
            iterations=iters,
            cost=cost,
            t_step_s=time.perf_counter() - t_start,
            t_solve_s=t_solve,
            max_slack_m=max(max_slack, 0.0),
            predicted_tip=tips,
            fallback=fallback,
        )
        return plan[0].copy()

    def describe(self) -> dict[str, Any]:
        """Settings and solver options (JSON-ready)."""
        return {"mpc": self.config.to_dict(), "solver_options": self.config.solver_options(), "weights": self._weights.to_dict()}


# ------------------------------------------------------------- MPPI <-> MPC warm starts
class _MPPIMPCPair:
    """Shared plumbing of the two MPPI/MPC combinations: both controllers get every reset,
    weight and bound change; solver statuses are the MPC's."""

    def __init__(self, mppi: Any, mpc: GradientMPC) -> None:
        _check_pair(mppi, mpc)
        self.mppi, self.mpc = mppi, mpc
        self.spec = mpc.spec
        self.last_info = None

    @property
    def status_counts(self) -> collections.Counter:
        return self.mpc.status_counts

    def reset(self, seed: int | None = None) -> None:
        self.mppi.reset(seed)
        self.mpc.reset(seed)
        self.last_info = None

    def set_weights(self, weights: CostWeights | None = None, **changes: Any) -> CostWeights:
        self.mppi.set_weights(weights, **changes)
        return self.mpc.set_weights(weights, **changes)

    def set_bounds(self, q_min: Any = None, q_max: Any = None) -> None:
        self.mppi.set_bounds(q_min, q_max)
        self.mpc.set_bounds(q_min, q_max)


class MPCFromMPPI(_MPPIMPCPair):
    """``mpc<-mppi``: MPPI runs first; the gradient MPC starts from the MPPI plan (primal; its
    own shifted duals) and returns the command.  ``mppi`` and ``mpc`` are built controllers
    with the same horizon.  ``last_info`` is the MPC's; ``mppi_time_s`` the MPPI part of the last
    step."""

    def __init__(self, mppi: Any, mpc: GradientMPC) -> None:
        super().__init__(mppi, mpc)
        self.config = mpc.config
        self.mppi_time_s = 0.0

    def step(self, q: Any, tip_ref: Any, shape_ref: Any = None, obstacles: Any = None) -> np.ndarray:
        t0 = time.perf_counter()
        self.mppi.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.mppi_time_s = time.perf_counter() - t0
        cmd = self.mpc.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles, guess=self.mppi.plan)
        self.last_info = self.mpc.last_info
        return cmd


class MPPIFromMPC(_MPPIMPCPair):
    """``mppi+mpc``: the gradient MPC runs first (warm-started from its own shifted solution);
    its plan becomes the nominal sequence MPPI samples around (:meth:`MPPI.warm_start`), and
    MPPI's importance-weighted plan is the command -- the sampler keeps the MPPI barrier and can
    still leave a poor local optimum."""

    def __init__(self, mppi: Any, mpc: GradientMPC) -> None:
        super().__init__(mppi, mpc)
        self.config = mppi.config
        self.mpc_time_s = 0.0

    def step(self, q: Any, tip_ref: Any, shape_ref: Any = None, obstacles: Any = None) -> np.ndarray:
        t0 = time.perf_counter()
        self.mpc.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.mpc_time_s = time.perf_counter() - t0
        self.mppi.warm_start(self.mpc.plan)  # (T, nq) for this step
        cmd = self.mppi.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.last_info = self.mppi.last_info
        return cmd


def _check_pair(mppi: Any, mpc: Any) -> None:
    if not isinstance(mpc, GradientMPC):
        raise ValueError(f"mpc must be a GradientMPC, got {type(mpc).__name__}")
    if not hasattr(mppi, "step") or not hasattr(mppi, "config"):
        raise ValueError(f"mppi must be an MPPI controller, got {type(mppi).__name__}")
    if int(mppi.config.horizon) != mpc.config.horizon:
        raise ValueError(f"MPPI horizon {mppi.config.horizon} and MPC horizon {mpc.config.horizon} must be equal")
    if int(mppi.config.points_per_segment) != mpc.config.points_per_segment:
        raise ValueError("MPPI and MPC must use the same points_per_segment (the shape reference is shared)")
    if abs(float(mppi.config.dt) - mpc.config.dt) > 1e-12:
        raise ValueError(f"MPPI dt {mppi.config.dt} and MPC dt {mpc.config.dt} must be equal")
