"""The gradient MPC controller (see :mod:`cwbc.control.gradient_mpc` for the problem it solves).

Shapes: T horizon, nq actuation size, m backbone points.
"""

from __future__ import annotations

import collections
import time
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ...geometry import ObstacleLike, ObstacleSet, SDFObstacle
from ...model.kinematics import backbone
from ...model.symbolic import symbolic_model
from ...robot import RobotSpec
from ..costs import CostWeights, tip_nullspace_projector
from ..interface import _Bounds, _Weights
from ..validation import validate_instance, validate_seed, validate_step
from .config import _MM, SUCCESS_STATUSES, MPCConfig, MPCStepInfo
from .nlp import SymbolicBackbone, _build, _build_nlp, _shift, _Solver

__all__ = ["GradientMPC"]


class GradientMPC(_Bounds, _Weights):
    """Shape-aware whole-body MPC solved by gradient-based optimization (CasADi + IPOPT / SQP);
    a :class:`~cwbc.control.Controller`.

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
    :meth:`set_bounds`, :attr:`info` (:class:`MPCStepInfo`), :attr:`plan`; plus :attr:`status_counts`
    (solver status -> number of steps since construction, failures included; with the
    Gauss-Newton Hessian the status that ended the step) and :attr:`exact_fallbacks`.
    """

    def __init__(
        self,
        spec: RobotSpec,
        config: MPCConfig | None = None,
        weights: CostWeights | None = None,
        model: SymbolicBackbone | None = None,
    ) -> None:
        validate_instance(spec, RobotSpec, "spec")
        config = MPCConfig() if config is None else config
        weights = CostWeights() if weights is None else weights
        validate_instance(config, MPCConfig, "config")
        validate_instance(weights, CostWeights, "weights")
        self.spec = spec
        self.config = config
        self.pps = config.points_per_segment
        self.m = spec.n_segments * self.pps
        weights.point_scale(spec.n_segments, self.pps)
        self._weights = weights
        self._init_bounds()
        tr = config.trust_region
        self._reach = None if tr is None else (np.arange(1, config.horizon + 1) * tr)[:, None]
        self._model: SymbolicBackbone
        if model is None:
            self._model = symbolic_model(spec, self.pps)
        else:
            for attr in ("backbone", "jacobian"):
                if not isinstance(getattr(model, attr, None), ca.Function):
                    raise ValueError(
                        f"model must have casadi.Function attributes backbone (q -> x (3m,)) and jacobian; "
                        f"{attr} is missing (e.g. cwbc.learn.export.export_symbolic(...))"
                    )
            if (
                model.backbone.size1_in(0) * model.backbone.size2_in(0) != spec.nq
                or model.backbone.numel_out(0) != 3 * self.m
            ):
                raise ValueError(
                    f"model.backbone must map q ({spec.nq},) to x ({3 * self.m},) (points_per_segment = {self.pps}), "
                    f"got {model.backbone.numel_in(0)} -> {model.backbone.numel_out(0)}"
                )
            self._model = model
        self._custom = model is not None
        self._solvers: dict[tuple[int, int, bool, str], _Solver] = {}
        self.status_counts: collections.Counter[str] = collections.Counter()
        self.exact_fallbacks = 0  # Gauss-Newton solves redone with the exact Hessian
        self.solve_times: list[float] = []
        self.info: MPCStepInfo | None = None
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (primal and dual) and any hold of the exact Hessian.  ``seed``
        is accepted for interface compatibility; the solver is deterministic.  Status counts
        are kept."""
        if seed is not None:
            validate_seed(seed)
        self._plan: np.ndarray | None = None
        self._warm: dict[str, Any] | None = None
        self._exact_hold = 0  # steps left that skip Gauss-Newton after a fallback
        self.info = None

    def build(self, n_spheres: int = 0, n_capsules: int = 0, sdf: bool = False) -> None:
        """Build (or fetch from the cache) the solver for an obstacle structure ahead of time, so
        the first step with it is not slowed down by the build (with the Gauss-Newton Hessian
        also the exact-Hessian fallback)."""
        self._solver(int(n_spheres), int(n_capsules), bool(sdf))
        if self.config.hessian != "exact":
            self._solver(int(n_spheres), int(n_capsules), bool(sdf), exact=True)

    def _solver(self, ks: int, kc: int, sdf: bool, exact: bool = False) -> _Solver:
        """The solver of an obstacle structure; ``exact``: with the exact Hessian whatever the
        configured one (the Gauss-Newton fallback)."""
        cfg = self.config.replace(hessian="exact") if exact else self.config
        if not self._custom:
            return _build(self.spec, cfg, ks, kc, sdf)
        key = (ks, kc, sdf, cfg.hessian)
        if key not in self._solvers:
            self._solvers[key] = _build_nlp(self.spec, cfg, ks, kc, sdf, self._model)
        return self._solvers[key]

    def _backbones(self, U: np.ndarray) -> np.ndarray:
        """Backbones (..., m, 3) of actuations (..., nq) under the controller's model."""
        if not self._custom:
            return backbone(self.spec, U, self.pps)
        flat = U.reshape(-1, self.spec.nq)
        X = np.asarray(self._model.backbone.map(flat.shape[0])(flat.T)).T  # (n, 3m)
        return X.reshape(U.shape[:-1] + (self.m, 3))

    def _bounds_changed(self) -> None:
        if self._plan is not None:
            np.clip(self._plan, self._lo, self._hi, out=self._plan)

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

    def _params(
        self,
        sol: _Solver,
        q: np.ndarray,
        ref: np.ndarray,
        sref: np.ndarray | None,
        obs: ObstacleSet | SDFObstacle | None,
        x_cur: np.ndarray,
        guess: np.ndarray,
    ) -> np.ndarray:
        """The NLP's parameter vector for one step: q (nq,), ref (T, 3), sref (T, m, 3) or None,
        the obstacles, x_cur (m, 3) the backbone at q, guess (T, nq) the primal start (where an
        SDF is linearized)."""
        spec, T, m = self.spec, self.config.horizon, self.m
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
        if wp > 0 and J is not None:
            p[L["P"]] = tip_nullspace_projector(J[-3:]).reshape(-1, order="F")
            p[L["q_rest"]] = 0.5 * (self._lo + self._hi)
        p[L["clearance"]] = w.clearance + w.clearance_margin
        if self.config.model == "linear" and J is not None:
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
                inv = np.broadcast_to(obs.capsule_inv_length2, (T, obs.n_capsules))
                p[L["cap_a"]] = a.reshape(-1)
                p[L["cap_b"]] = b.reshape(-1)
                p[L["cap_inv"]] = inv.reshape(-1)
                p[L["cap_r"]] = obs.capsule_radii
        elif isinstance(obs, SDFObstacle):
            xb = self._backbones(guess)  # (T, m, 3) at the warm start
            nrm, off = obs.linearize(xb)  # (T, m, 3), (T, m): d(x) ~ nrm . x + off
            p[L["sdf_n"]] = nrm.reshape(-1)
            p[L["sdf_b"]] = off.reshape(-1)
        return p

    def step(
        self,
        q: ArrayLike,
        tip_ref: ArrayLike,
        shape_ref: ArrayLike | None = None,
        obstacles: ObstacleLike = None,
        *,
        guess: ArrayLike | None = None,
    ) -> np.ndarray:
        """One control step; the same arguments as :meth:`cwbc.control.MPPI.step`.

        q (nq,) applied actuation; tip_ref (T, 3) or (3,); shape_ref None, (m, 3) or (T, m, 3);
        obstacles None, Sphere, Capsule, list, ObstacleSet (batch () or (T,)) or SDFObstacle.
        ``guess`` (T, nq), optional: primal start instead of the shifted previous plan (the
        duals are still the shifted previous ones).  Returns q_next (nq,), inside the bounds.
        """
        t_start = time.perf_counter()
        q, ref, sref, obs = validate_step(self.spec, q, tip_ref, shape_ref, obstacles, self.config.horizon, self.m)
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
        # Gauss-Newton first, unless a recent step needed the exact Hessian (then it is held
        # for gn_retry_after steps: a pressed clearance tends to stay pressed for a while)
        gauss_newton = cfg.hessian != "exact" and self._exact_hold == 0
        if cfg.hessian != "exact" and not gauss_newton:
            self._exact_hold -= 1
            sol = self._solver(ks, kc, sdf, exact=True)
        res, status, success, iters, t_solve = _solve(sol, args)
        exact_fallback = gauss_newton and not success
        if exact_fallback:  # Gauss-Newton did not converge: the exact Hessian, from the same start
            self.exact_fallbacks += 1
            self._exact_hold = cfg.gn_retry_after
            res, status, success, it2, t2 = _solve(self._solver(ks, kc, sdf, exact=True), args)
            iters, t_solve = iters + it2, t_solve + t2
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
        self.info = MPCStepInfo(
            status=status,
            success=success,
            iterations=iters,
            cost=cost,
            t_step_s=time.perf_counter() - t_start,
            t_solve_s=t_solve,
            max_slack_m=max(max_slack, 0.0),
            predicted_tip=tips,
            fallback=fallback,
            exact_fallback=exact_fallback,
            hessian="gauss-newton" if gauss_newton and not exact_fallback else "exact",
        )
        return plan[0].copy()

    def describe(self) -> dict[str, Any]:
        """Settings and solver options (JSON-ready)."""
        return {
            "mpc": self.config.to_dict(),
            "solver_options": self.config.solver_options(),
            "weights": self._weights.to_dict(),
        }


def _solve(sol: _Solver, args: dict[str, Any]) -> tuple[dict[str, Any], str, bool, int, float]:
    """One solver call: the result, return status, whether it counts as converged, iterations
    and the wall time of the call, s."""
    t_s = time.perf_counter()
    res = sol.solver(**args)
    t_solve = time.perf_counter() - t_s
    try:
        stats = sol.solver.stats()
    except RuntimeError:  # seen with some sqpmethod failures
        stats = {"return_status": "stats_unavailable", "success": False}
    status = str(stats.get("return_status", "unknown"))
    success = bool(stats.get("success", False)) or status in SUCCESS_STATUSES
    return res, status, success, int(stats.get("iter_count", -1)), t_solve
