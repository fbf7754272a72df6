"""Settings, step diagnostics and constants of the gradient MPC (:mod:`cwbc.control.gradient_mpc`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..._checks import bounded, check_number, choice, config_from_dict, flag, validate_fields
from ..interface import ControlInfo
from ..validation import max_step_for_toml

__all__ = [
    "MPCConfig",
    "MPCStepInfo",
    "MPC_MODELS",
    "MPC_SOLVERS",
    "OBSTACLE_MODES",
    "CLEARANCE_ROWS",
    "MPC_HESSIANS",
    "OBJ_SCALE",
    "SUCCESS_STATUSES",
]

MPC_MODELS = ("nonlinear", "linear")
MPC_SOLVERS = ("ipopt", "sqp")
OBSTACLE_MODES = ("soft", "hard")
CLEARANCE_ROWS = ("points", "ks")
MPC_HESSIANS = ("exact", "gauss-newton")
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
        ``qrqp`` QP solver (exact Hessian, no convexification: a non-convex QP is reported as
        a failed status; at most 200 qrqp iterations per QP).  SQP suits the linear model
        without obstacles (a convex QP, solved in one iteration); use IPOPT with the nonlinear
        model (its exact Hessian is indefinite) and with obstacles (qrqp's active set on the
        clearance rows is slow).  ``docs/concepts/control-notes.md`` has the measurements.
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
    clearance_rows : "points" | "ks"
        One clearance row per (step, point, obstacle) ("points", T m k rows), or one per
        (step, obstacle) ("ks", T k rows): the Kreisselmeier-Steinhauser soft minimum
        ``KS = dmin - log(sum_i exp(-rho (d_i - dmin))) / rho`` of the point distances, a smooth
        lower bound of the nearest one (``dmin - log(m) / rho <= KS <= dmin``), so the aggregated
        row keeps every point's clearance and is at most ``log(m) / rho`` more conservative.
        Fewer rows make the KKT system IPOPT factorises much smaller.
    ks_rho : float
        The KS sharpness rho, 1/m (1000: at most ln(30)/1000 = 3.4 mm conservative with 30
        points, much less when one point is nearest by a few mm).
    hessian : "exact" | "gauss-newton"
        The Hessian of the Lagrangian the solver is given: exact (CasADi's symbolic second
        derivatives, the model's and the clearance rows' curvature included), or the
        generalized Gauss-Newton one ``A^T H A`` -- ``H`` the constant Hessian of the objective,
        a convex quadratic of the actuations, backbones and slacks, ``A`` the model's Jacobian
        -- which drops the model's and the constraints' curvature: positive semi-definite and
        about a quarter of the exact one's evaluation cost.  Exact for the linear model's
        objective.  It converges as fast as the exact Hessian while the clearance multipliers
        are small and slowly (linearly) where a clearance row is pushed hard (a target inside
        an obstacle): a Gauss-Newton solve that has not converged in ``gn_max_iter``
        iterations is redone with the exact Hessian from the same start (counted in
        :attr:`GradientMPC.exact_fallbacks`), so every step ends with the exact-Hessian status
        where Gauss-Newton fails; the next ``gn_retry_after`` steps then use the exact Hessian
        directly (a pressed clearance stays pressed for a while).
        ``docs/results/gradient-mpc-comparison.md`` has the measurements.
    gn_max_iter : int
        Iteration limit of a Gauss-Newton solve before the exact-Hessian fallback.
    gn_retry_after : int
        Steps solved with the exact Hessian after a fallback before Gauss-Newton is tried again
        (0: on every step).
    seed : int
        Accepted for interface compatibility with the seeded controllers (the solver is
        deterministic).
    """

    horizon: int = bounded(10, ge=1, integer=True)
    dt: float = bounded(0.05, gt=0)
    model: str = choice("nonlinear", MPC_MODELS)
    solver: str = choice("ipopt", MPC_SOLVERS)
    points_per_segment: int = bounded(10, ge=1, integer=True)
    max_iter: int = bounded(100, ge=1, integer=True)
    tol: float = bounded(1e-8, gt=0)
    obstacle_mode: str = choice("soft", OBSTACLE_MODES)
    max_step: float | str | None = "auto"
    warm_start: bool = flag(True)
    mu_init: float = bounded(1e-4, gt=0)
    clearance_rows: str = choice("points", CLEARANCE_ROWS)
    ks_rho: float = bounded(1000.0, gt=0)
    hessian: str = choice("exact", MPC_HESSIANS)
    gn_max_iter: int = bounded(15, ge=1, integer=True)
    gn_retry_after: int = bounded(5, ge=0, integer=True)
    seed: int = bounded(0, ge=0, integer=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        ms = self.max_step
        if isinstance(ms, str):
            if ms != "auto":
                raise ValueError(f"max_step must be a positive number of metres, None or 'auto', got {ms!r}")
        elif ms is not None:
            v = float(ms) if not isinstance(ms, bool) and isinstance(ms, (int, float)) else None
            if v is None:
                raise ValueError(f"max_step must be a positive number of metres, None or 'auto', got {ms!r}")
            object.__setattr__(self, "max_step", None if v == math.inf else check_number(v, "max_step", strict=True))

    @property
    def trust_region(self) -> float | None:
        """``max_step`` resolved ("auto" -> 2e-3 m for the linear model, None for the nonlinear)."""
        if isinstance(self.max_step, str):  # "auto" (validated)
            return 2e-3 if self.model == "linear" else None
        return self.max_step

    def replace(self, **changes: Any) -> MPCConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["max_step"] = max_step_for_toml(d["max_step"])
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCConfig:
        return config_from_dict(cls, data, "MPC")

    def solver_options(self) -> dict[str, Any]:
        """The options handed to ``casadi.nlpsol`` (reported with the timings); with the
        Gauss-Newton Hessian the iteration limit is ``gn_max_iter`` and the Hessian function is
        added when the NLP is built."""
        max_iter = self.gn_max_iter if self.hessian == "gauss-newton" else self.max_iter
        if self.solver == "ipopt":
            opts: dict[str, Any] = {
                "print_time": False,
                "error_on_fail": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": max_iter,
                "ipopt.tol": self.tol,
                "ipopt.acceptable_tol": 1e-6,
                "ipopt.nlp_scaling_method": "none",
                "ipopt.mu_init": self.mu_init,
                "ipopt.linear_solver": "mumps",
            }
            if self.warm_start:
                opts.update(
                    {
                        "ipopt.warm_start_init_point": "yes",
                        "ipopt.warm_start_bound_push": 1e-9,
                        "ipopt.warm_start_bound_frac": 1e-9,
                        "ipopt.warm_start_slack_bound_push": 1e-9,
                        "ipopt.warm_start_slack_bound_frac": 1e-9,
                        "ipopt.warm_start_mult_bound_push": 1e-9,
                    }
                )
            return opts
        qp_opts = {
            "print_iter": False,
            "print_header": False,
            "print_info": False,
            "error_on_fail": False,
            "max_iter": 200,
        }
        return {
            "qpsol": "qrqp",
            "qpsol_options": qp_opts,
            "hessian_approximation": "exact",
            "max_iter": max_iter,
            "tol_du": self.tol,
            "tol_pr": self.tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }


@dataclass(frozen=True, kw_only=True)
class MPCStepInfo(ControlInfo):
    """Diagnostics of the last :meth:`GradientMPC.step` (a :class:`~cwbc.control.ControlInfo`).

    status : solver return status; success : it counts as converged (:data:`SUCCESS_STATUSES`);
    iterations; cost : the objective (unscaled, same units as
    :func:`~cwbc.control.horizon_cost`) at the solution; t_step_s : the whole step; t_solve_s :
    the solver call; max_slack_m : largest
    clearance slack (0 when the clearance holds or there is no obstacle); predicted_tip (T, 3)
    along the new plan under the model; fallback : the solver returned no usable point and
    the shifted previous plan was used; exact_fallback : the Gauss-Newton solve did not converge
    and the exact-Hessian one gave the result (``iterations`` and ``t_solve_s`` count both);
    hessian : the Hessian of the solve that gave the result ("exact" or "gauss-newton").
    """

    success: bool
    iterations: int
    t_solve_s: float
    max_slack_m: float
    predicted_tip: np.ndarray
    fallback: bool = False
    exact_fallback: bool = False
    hessian: str = "exact"
