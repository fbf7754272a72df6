"""Numpy-vectorized Model Predictive Path Integral (MPPI) whole-body controller.

Shapes: K samples, T horizon, nq actuation size, m backbone points.

Each :meth:`MPPI.step`:

1. validates the current actuation ``q (nq,)`` and the references;
2. re-estimates the backbone ``x0 (m, 3)`` and its Jacobian ``J (3m, nq)`` at ``q`` by
   batch central differences (one batch of 1 + 2 nq backbones; identical to
   ``cwbc.jacobian(..., method="central")``);
3. shifts the previous plan one step (warm start), clamps it into the bounds of this step
   (actuation bounds intersected with the trust region, ``max_step``);
4. solves the linearized objective (an exact quadratic in the sequence under the first-order
   model, :class:`cwbc.control.costs.LinearizedCost`) for its box-constrained minimum, the
   *guide* (``lq_guide``, see below);
5. samples K sequences: ``(1 - lq_guide) K`` around the shifted plan with time-correlated
   noise, ``lq_guide K`` around the guide with small constant offsets; every sequence is
   clamped into the bounds and the perturbation is what remains after the clamp;
6. evaluates them through the paper's first-order model ``x_t = x0 + J (q_t - q0)``
   (``rollout="linear"``, the quadratic form: no (K, T, 3m) array is formed) or through the
   full batch kinematics on all K T configurations (``rollout="nonlinear"``), plus the
   obstacle barrier on the predicted backbones when obstacles are given;
7. weights the samples with ``exp(-(S - min S) / lambda)`` and takes the weighted mean of
   the (clamped) sequences as the new plan; returns its first entry.

**Sampled variable and noise.**  The controller samples the *absolute actuation sequence*
(the plan of set-points) around the warm start.  With the quasi-static kinematic model the
actuation *is* the state, so a perturbed set-point is directly a perturbed shape, and the
clamp into the actuation box is exact (no integration of increments that could leave the
box).  The noise is time-correlated: independent N(0, sigma^2) values at ``noise_knots``
knots over the horizon, linearly interpolated in between and renormalized so every step has
standard deviation sigma.  With 2 knots a candidate has 2 nq random numbers instead of T nq:
the samples cover the space more densely and drawing them (the dominant cost of a step) is
cheaper.  sigma is chosen on the scale of the tip motion per control step (1 mm of base
cable moves the tip about 13 mm, so the default 3e-4 m is a ~4 mm tip perturbation), not on
the scale of the workspace: a sigma that explores the whole workspace cannot resolve a
millimetre.

**The guide.**  Under the first-order model the obstacle-free objective is an exact quadratic
in the sequence, so its box-constrained minimum costs one (T nq) x (T nq) Cholesky solve plus
a few active-set corrections.  A fraction ``lq_guide`` of the samples is drawn around that
minimum, the rest around the shifted plan; the importance weights then choose between
"continue the previous plan" and "the model optimum", and obstacles (absent from the guide)
are still handled by the sampling: when the guide's neighbourhood violates the clearance the
barrier gives it zero weight.  Without obstacles the costs of the samples around the guide
need no (K, T, nq) arrays (an exact quadratic in their offset), so the step is cheaper the
more samples sit there.

**Later iterations** (``iterations``, only in steps where the barrier acted on a sample of the
guide group of the first, ``refine_trigger``: elsewhere the guide, or its clear neighbourhood,
already is the bounded minimum of the objective).  The guide ignores the obstacles, so when
one approaches, its samples are barred and the plan falls back to the noisy shifted-plan group.
Each further iteration draws samples around the weighted plan and evaluates them with the same
cost: blends ``plan + b_t (guide - plan)``, ``b_t`` linear in t between two uniform [0, 1]
draws (how far toward the guide the plan can go and stay clear), with time-correlated noise
projected into the null space of the tip Jacobian (posture changes that leave the tip on its
reference to first order, so the body can bend away from the obstacle), and noise of
``refine_sigma_scale`` sigma around the plan, which is itself sample 0.

**Trust region.**  The Jacobian is taken at the current actuation only; ``max_step`` bounds
how far step t of a sequence may move from it (``(t + 1) max_step`` per entry, default 2 mm),
so the linear prediction stays accurate and the clearance the barrier predicts is the one the
robot gets, to about 0.1 mm.  Give the barrier a margin of that size (``clearance = 0.021``
for a hard 0.02 m) where the clearance is a requirement.

**Control-cost term.**  ``control_cost = gamma`` adds the MPPI term
``gamma lambda (u - q)^T Sigma^-1 eps`` with the passive action "hold the current actuation";
it is off by default (on this robot it makes tracking worse).

The measurements behind these defaults (plain MPPI against the guide, the split, sigma, the
trust region, the control-cost term) are in ``docs/concepts/control-notes.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._checks import bounded, check_number, choice, config_from_dict, flag, validate_fields
from ..geometry import ObstacleLike
from ..model.jacobian import DEFAULT_EPS
from ..model.kinematics import backbone
from ..robot import RobotSpec
from .costs import CostWeights, horizon_cost, tip_nullspace_projector
from .interface import BackboneModel, ControlInfo, _Bounds, _Weights
from .linearized_cost import LinearizedCost
from .mppi_refine import draw_refinement
from .validation import max_step_for_toml, validate_instance, validate_seed, validate_step

__all__ = ["MPPIConfig", "MPPI", "StepInfo", "ROLLOUTS"]

ROLLOUTS = ("linear", "nonlinear")
REFINE_TRIGGERS = ("guide", "any")


@dataclass(frozen=True)
class MPPIConfig:
    """Settings of :class:`MPPI` (validated at construction).

    Parameters
    ----------
    samples : int
        K, number of sampled sequences (paper: 1000).
    horizon : int
        T, steps in a sequence (paper: 10).
    temperature : float
        lambda of the importance weights ``exp(-(S - min S) / lambda)`` (paper: 0.001).
    noise_sigma : float or sequence
        Standard deviation of the actuation perturbation per step, metres: one number for every
        entry, three numbers for the ``[dL, c1, c2]`` of every segment, or nq numbers.
        Default 3e-4 m (the paper's covariance 5e-5 I is sigma = 7.1e-3 m; see the module
        docstring for the choice).
    noise_knots : int
        Independent noise values per sequence, spread over the horizon and linearly
        interpolated (1 = one offset for the whole sequence, ``horizon`` = white noise).
    dt : float
        Control period, s (default 0.05).  The quasi-static model has no time constant, so the
        controller itself does not use dt: it documents the rate the references must be sampled
        at (``tip_ref[t]`` is the target at ``(t + 1) dt`` from now), for the runner and the
        hardware loop.
    seed : int
        Seed of the controller's own ``numpy.random.Generator``.
    rollout : "linear" | "nonlinear"
        First-order Jacobian model (fast) or full batch kinematics on all K T samples.
    points_per_segment : int
        Backbone points per segment used by the cost (m = n_segments * points_per_segment).
    include_nominal : bool
        Evaluate the unperturbed warm-start plan as one of the K samples (it can then only be
        replaced by a better one).
    control_cost : float
        gamma in [0, 1] of the MPPI control-cost term ``gamma lambda sum_t (u_t - q)^T
        Sigma^-1 eps_t``, with the passive action "hold the current actuation q" (0 disables).
    lq_guide : float
        Fraction in [0, 1] of the samples centred on the minimizer of the linearized
        (quadratic) objective, clamped into the bounds, instead of on the shifted plan.  The
        linear model makes the obstacle-free objective an exact quadratic in the sequence, so
        its minimum is one small linear solve; sampling around it as well lets the importance
        weights pick between "continue the previous plan" and "jump to the model optimum"
        (obstacles and bounds are still handled by the sampling).  0 gives plain MPPI.
        Default 0.75 (measured in ``docs/concepts/control-notes.md``).
    guide_noise_scale : float
        Noise of the samples around the LQ minimizer, as a multiple of ``noise_sigma`` (> 0):
        that centre is already accurate, so small perturbations refine it while the samples
        around the shifted plan keep exploring at the full scale.  They are constant offsets
        over the horizon (one draw per sample and entry).
    max_step : float or None
        Trust region of the first-order model, metres (default 2e-3): step t of every sequence
        stays within ``(t + 1) * max_step`` of the current actuation in every entry (``None``:
        only the bounds).  The Jacobian is taken at the current actuation; a plan that moves several
        millimetres of cable in one step leaves the region where it is accurate (the tip moves
        ~13 mm per mm of base cable), which costs overshoot and, with obstacles, clearance.
        ``inf`` means the same as ``None`` (TOML has no null).
    iterations : int
        Sampling iterations in a step where the barrier acts (>= 1, default 2; module docstring).
    refine_sigma_scale, refine_blend, refine_nullspace, refine_samples
        Of the iterations after the first: noise around the plan (multiple of ``noise_sigma``,
        > 0); share in [0, 1] of blends toward the guide; their tip-null-space noise (multiple
        of ``noise_sigma``, >= 0, default 3; 0: constant ``guide_noise_scale`` offsets instead);
        samples (0 = ``samples``, else >= 2, at most ``samples`` are drawn; default 500: as good
        as all 1000 on the obstacle scenario, at half the cost, ``docs/concepts/control-notes.md``).
    refine_trigger : "guide" | "any"
        When the later iterations run: "guide" (default) only in steps where the barrier acted on
        a sample of the guide group (the guide's neighbourhood is barred, so the plan falls back
        to the noisier shifted-plan group), "any" in steps where it acted on any sample of the
        first iteration.  Without a guide (``lq_guide = 0``) both mean "any".
    """

    samples: int = bounded(1000, ge=2, integer=True)
    horizon: int = bounded(10, ge=1, integer=True)
    temperature: float = bounded(1e-3, gt=0)
    noise_sigma: float | Sequence[float] = 3e-4
    noise_knots: int = bounded(2, ge=1, integer=True)
    dt: float = bounded(0.05, gt=0)
    seed: int = bounded(0, ge=0, integer=True)
    rollout: str = choice("linear", ROLLOUTS)
    points_per_segment: int = bounded(10, ge=1, integer=True)
    include_nominal: bool = flag(True)
    control_cost: float = bounded(0.0, ge=0, le=1)
    lq_guide: float = bounded(0.75, ge=0, le=1)
    guide_noise_scale: float = bounded(0.1, gt=0)
    max_step: float | None = bounded(2e-3, gt=0, optional=True)
    iterations: int = bounded(2, ge=1, integer=True)
    refine_sigma_scale: float = bounded(0.5, gt=0)
    refine_blend: float = bounded(0.5, ge=0, le=1)
    refine_nullspace: float = bounded(3.0, ge=0)
    refine_samples: int = bounded(500, ge=0, integer=True)
    refine_trigger: str = choice("guide", REFINE_TRIGGERS)

    def __post_init__(self) -> None:
        if isinstance(self.max_step, float) and self.max_step == math.inf:
            object.__setattr__(self, "max_step", None)  # inf (TOML has no null) = no trust region
        validate_fields(self)
        raw = self.noise_sigma
        sig: tuple[float, ...]
        bad = f"noise_sigma must be a number or a sequence of numbers (metres), got {raw!r}"
        if isinstance(raw, bool):
            raise ValueError(bad)
        if isinstance(raw, (int, float, np.floating, np.integer)):
            sig = (check_number(raw, "noise_sigma"),)
        else:
            try:
                sig = tuple(float(s) for s in raw)
            except (TypeError, ValueError):
                raise ValueError(bad) from None
            if not sig:
                raise ValueError("noise_sigma must not be empty")
            for i, s in enumerate(sig):
                check_number(s, f"noise_sigma[{i}]")
        if all(s == 0 for s in sig):
            raise ValueError("noise_sigma must have at least one entry > 0 (otherwise MPPI cannot explore)")
        object.__setattr__(self, "noise_sigma", sig[0] if len(sig) == 1 else sig)
        if self.noise_knots > self.horizon:
            raise ValueError(f"noise_knots must be in [1, horizon = {self.horizon}], got {self.noise_knots}")
        if self.refine_samples == 1:
            raise ValueError(
                f"refine_samples must be 0 (= samples) or >= 2 (at most samples are drawn), got {self.refine_samples}"
            )

    def sigma_vector(self, spec: RobotSpec) -> np.ndarray:
        """``noise_sigma`` expanded to shape (nq,) for ``spec``."""
        sig = np.atleast_1d(np.asarray(self.noise_sigma, dtype=float))
        if sig.size == 1:
            return np.full(spec.nq, sig[0])
        if sig.size == 3:
            return np.tile(sig, spec.n_segments)
        if sig.size == spec.nq:
            return sig.copy()
        raise ValueError(f"noise_sigma has {sig.size} entries; give 1, 3 ([dL, c1, c2] per segment) or nq = {spec.nq}")

    def replace(self, **changes: Any) -> MPPIConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain values for TOML/JSON (``max_step=None`` is written as ``inf``)."""
        d = dataclasses.asdict(self)
        if isinstance(d["noise_sigma"], tuple):
            d["noise_sigma"] = list(d["noise_sigma"])
        d["max_step"] = max_step_for_toml(d["max_step"])
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPPIConfig:
        return config_from_dict(cls, data, "MPPI")


@dataclass(frozen=True, kw_only=True)
class StepInfo(ControlInfo):
    """Diagnostics of the last :meth:`MPPI.step` (a :class:`~cwbc.control.ControlInfo`).

    cost (= cost_min): smallest sampled cost; status: always "ok"; cost_nominal: cost of the
    warm-start plan (NaN when it is not sampled); ess: effective sample size ``1 / sum w^2``
    (1..K); entropy: of the importance weights, nats (0..log K); t_step_s / t_jacobian_s: wall
    time of the whole step and of the Jacobian + backbone update, s; predicted_tip (T, 3): the
    tip along the new plan under the rollout model; guide_weight: the share (0..1) of the
    importance weight carried by the samples around the QP guide (``lq_guide``; 0 without it):
    near 1 the step is the bounded QP's, near 0 the sampling around the shifted plan decided.
    """

    cost_min: float
    cost_nominal: float
    ess: float
    entropy: float
    t_jacobian_s: float
    predicted_tip: np.ndarray
    guide_weight: float = 0.0


def _knot_weights(T: int, n_knots: int) -> np.ndarray:
    """Interpolation matrix (T, n_knots): linear between knots spread evenly over [0, T-1],
    each row normalized to unit norm (every step gets variance sigma^2)."""
    if n_knots == T:
        return np.eye(T)
    if n_knots == 1:
        return np.ones((T, 1))
    pos = np.linspace(0.0, n_knots - 1.0, T)
    W = np.zeros((T, n_knots))
    lo = np.minimum(np.floor(pos).astype(int), n_knots - 2)
    frac = pos - lo
    W[np.arange(T), lo] = 1.0 - frac
    W[np.arange(T), lo + 1] = frac
    return W / np.linalg.norm(W, axis=1, keepdims=True)


class MPPI(_Bounds, _Weights):
    """Shape-aware whole-body MPPI controller (a :class:`~cwbc.control.Controller`).

    Parameters
    ----------
    spec : RobotSpec
    config : MPPIConfig
    weights : CostWeights
    model : None or an object with ``spec`` and ``backbone(q (..., nq), points_per_segment)
        -> (..., m, 3)``, e.g. a learned :class:`cwbc.learn.HybridModel`; it replaces the
        kinematic model in the Jacobian estimate (one batch of ``1 + 2 nq`` configurations per
        step) and in the nonlinear rollout.  It must describe the same robot as ``spec``.

    Use :meth:`step` once per control period.  :meth:`set_weights` and :meth:`set_bounds`
    change the objective and the actuation bounds between steps without rebuilding; the
    warm start is kept.  :meth:`reset` forgets the plan and restarts the random stream.
    :attr:`info` (:class:`StepInfo`) describes the last step.
    """

    def __init__(
        self,
        spec: RobotSpec,
        config: MPPIConfig | None = None,
        weights: CostWeights | None = None,
        model: BackboneModel | None = None,
    ) -> None:
        validate_instance(spec, RobotSpec, "spec")
        if model is not None:
            if not callable(getattr(model, "backbone", None)):
                raise ValueError(
                    "model must have a backbone(q, points_per_segment) method (e.g. cwbc.learn.HybridModel)"
                )
            mspec = getattr(model, "spec", None)
            if mspec is not None and (mspec.segments != spec.segments):
                raise ValueError("model describes a different robot than spec (segment geometry or limits differ)")
        self.model = model
        self._backbone: Callable[[np.ndarray, int], np.ndarray] = (
            self._kinematic_backbone if model is None else model.backbone
        )
        # a model that linearizes itself (cwbc.learn.FastHybrid: backbone and exact Jacobian in one pass)
        self._linearize = getattr(model, "backbone_and_jacobian", None)
        config = MPPIConfig() if config is None else config
        weights = CostWeights() if weights is None else weights
        validate_instance(config, MPPIConfig, "config")
        validate_instance(weights, CostWeights, "weights")
        self.spec = spec
        self.config = config
        weights.point_scale(spec.n_segments, config.points_per_segment)  # validates segment_shape_scale
        self._weights = weights
        K, T, nq = config.samples, config.horizon, spec.nq
        self.pps = config.points_per_segment
        self.m = spec.n_segments * self.pps
        self._sigma = config.sigma_vector(spec)
        self._W = _knot_weights(T, config.noise_knots)
        self._white = config.noise_knots == T
        self._init_bounds()
        # sample groups: [0, n_warm) around the shifted plan, [n_warm, K) around the LQ minimizer
        n_guide = int(round(K * config.lq_guide))
        if config.lq_guide > 0:
            n_guide = max(n_guide, 1)
        self._n_warm = K - n_guide
        # model evaluation: q0 and the 2 nq central-difference perturbations in one batch
        self._jac_eps = DEFAULT_EPS
        self._delta = np.concatenate([np.zeros((1, nq)), np.eye(nq), -np.eye(nq)]) * self._jac_eps
        # work arrays
        self._z = np.empty((self._n_warm, config.noise_knots, nq))
        self._zg = np.empty((n_guide, nq))
        self._S = np.empty(K)
        self._sigma_guide = self._sigma * config.guide_noise_scale
        self._U = np.empty((K, T, nq))
        self._w = np.empty(K)
        self._lo_f = np.empty(T * nq)
        self._hi_f = np.empty(T * nq)
        self._cost = LinearizedCost(K, T, nq, self.m)
        with np.errstate(divide="ignore"):
            self._inv_var = np.where(self._sigma > 0, 1.0 / self._sigma**2, 0.0)
        self._set_flat_bounds()
        self._reach = None if config.max_step is None else (np.arange(1, T + 1) * config.max_step)[:, None]
        self.info: StepInfo | None = None
        self.reset()

    # ----------------------------------------------------------------- state
    def reset(self, seed: int | None = None) -> None:
        """Forget the warm-start plan and restart the random stream from ``seed`` (default: the
        config's seed), so a reset controller repeats its first run exactly."""
        s = self.config.seed if seed is None else validate_seed(seed)
        self._rng = np.random.Generator(np.random.SFC64(s))
        self._plan: np.ndarray | None = None
        self.info = None

    @property
    def max_step(self) -> float | None:
        """The trust region in use: the largest change of any actuation entry per horizon step
        from the current actuation (m), or None when off."""
        return None if self._reach is None else float(self._reach[0, 0])

    def set_max_step(self, max_step: float | None) -> None:
        """Change the trust region at run time (m per horizon step, > 0; None switches it off),
        e.g. to plan at the speed a task manager lets through."""
        if max_step is None:
            self._reach = None
            return
        v = float(max_step)
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"max_step must be a positive number of metres per step or None, got {max_step!r}")
        self._reach = (np.arange(1, self.config.horizon + 1) * v)[:, None]

    def _bounds_changed(self) -> None:
        self._set_flat_bounds()
        if self._plan is not None:
            np.clip(self._plan, self._lo, self._hi, out=self._plan)

    def _set_flat_bounds(self) -> None:
        T = self.config.horizon
        self._q_rest = 0.5 * (self._lo + self._hi)
        self._lo_f[:] = np.tile(self._lo, T)
        self._hi_f[:] = np.tile(self._hi, T)

    def _step_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the sequence entries this step, each (T, nq): the run-time bounds,
        intersected with the trust region ``|U_t - q| <= (t + 1) max_step``."""
        T, nq = self.config.horizon, self.spec.nq
        lo = self._lo_f.reshape(T, nq)
        hi = self._hi_f.reshape(T, nq)
        if self.config.max_step is None:
            return lo, hi
        r = self._reach  # (T, 1)
        return np.clip(q - r, lo, hi), np.clip(q + r, lo, hi)

    def _kinematic_backbone(self, q: np.ndarray, pps: int) -> np.ndarray:
        return backbone(self.spec, q, pps)

    def _model(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Backbone x0 (m, 3) and central-difference Jacobian J (3m, nq) at q, from one batch
        evaluation (identical to ``cwbc.jacobian(spec, q, pps, method="central")``).  Used by
        every rollout: the guide and the posture projector need J."""
        if self._linearize is not None:
            x0, J = self._linearize(q, self.pps)
            return np.asarray(x0, dtype=float), np.asarray(J, dtype=float)
        nq = self.spec.nq
        pts = self._backbone(q + self._delta, self.pps)  # (1 + 2 nq, m, 3)
        flat = pts.reshape(1 + 2 * nq, -1)
        J = (flat[1 : nq + 1] - flat[nq + 1 :]).T * (0.5 / self._jac_eps)
        return pts[0], J

    @property
    def plan(self) -> np.ndarray | None:
        """The current plan (T, nq), a copy (``None`` before the first step)."""
        return None if self._plan is None else self._plan.copy()

    def warm_start(self, plan: ArrayLike) -> None:
        """Make ``plan (T, nq)`` the nominal sequence the next :meth:`step` samples around
        (instead of the shifted previous plan), e.g. a gradient MPC's solution.  It is clamped
        into the current bounds."""
        T, nq = self.config.horizon, self.spec.nq
        arr = np.asarray(plan, dtype=float)
        if arr.shape != (T, nq) or not np.all(np.isfinite(arr)):
            raise ValueError(f"plan must be a finite array of shape ({T}, {nq}), got shape {arr.shape}")
        arr = np.clip(arr, self._lo, self._hi)
        # step() shifts the stored plan by one before sampling: store it one step back
        self._plan = np.vstack([arr[:1], arr[:-1]]) if T > 1 else arr.copy()

    # ------------------------------------------------------------------ step
    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        """One control step.

        Parameters
        ----------
        q : array (nq,)
            Actuation applied now (measured or last commanded), inside the robot's limits.
        tip_ref : array (T, 3)
            Tip targets for the next T steps, metres; ``tip_ref[0]`` is the target of the
            command returned now.  A single point (3,) is held over the horizon.
        shape_ref : None, array (m, 3) or (T, m, 3)
            Desired backbone (``m = n_segments * points_per_segment`` points); ``None``
            regularizes toward the current backbone.
        obstacles : None, Sphere, Capsule, list of them, ObstacleSet or SDFObstacle
            Static, or an ObstacleSet with batch shape (T,) giving their positions at each step;
            an SDFObstacle wraps any vectorized signed-distance function (e.g. an airway wall).

        Returns
        -------
        q_next : array (nq,), the command, inside the robot's limits and the run-time bounds.
        """
        t_start = time.perf_counter()
        q, ref, sref, obs = validate_step(self.spec, q, tip_ref, shape_ref, obstacles, self.config.horizon, self.m)
        cfg, spec = self.config, self.spec
        K, T, nq = cfg.samples, cfg.horizon, spec.nq
        lo, hi = self._step_bounds(q)  # (T, nq)
        w = self._weights

        # model at the current actuation
        t_j = time.perf_counter()
        x0, J = self._model(q)
        t_jac = time.perf_counter() - t_j

        # warm start: shift the previous plan, clamp into the current bounds
        if self._plan is None:
            nominal = np.clip(np.broadcast_to(q, (T, nq)), lo, hi)
        else:
            nominal = np.empty((T, nq))
            nominal[:-1] = self._plan[1:]
            nominal[-1] = self._plan[-1]
            np.clip(nominal, lo, hi, out=nominal)

        cost = self._cost
        P = tip_nullspace_projector(J[-3:])
        cost.update(J, x0, q, ref, w, shape_ref=sref, obstacles=obs, q_rest=self._q_rest, posture_projector=P)
        nw = self._n_warm
        guide = None
        if nw < K:
            guide = cost.minimizer(nominal, lo, hi)

        # sample: time-correlated noise around the shifted plan; around the guide (already the
        # model optimum, only its level needs refining) constant offsets, each entry clamped to
        # the largest offset that keeps the whole sequence inside the box
        U = self._U
        Uf = U.reshape(K, T * nq)
        if nw > 0:
            z = self._z
            self._rng.standard_normal(out=z)
            z *= self._sigma
            if cfg.include_nominal:
                z[0] = 0.0
            if self._white:
                U[:nw] = z
            else:
                np.matmul(self._W, z, out=U[:nw])
            Uf[:nw] += nominal.reshape(-1)
            np.maximum(Uf[:nw], lo.reshape(-1), out=Uf[:nw])
            np.minimum(Uf[:nw], hi.reshape(-1), out=Uf[:nw])
        delta = self._zg  # (n_guide, nq) offsets of the guide group, drawn when there is a guide
        if guide is not None:
            self._rng.standard_normal(out=delta)
            delta *= self._sigma_guide
            if cfg.include_nominal:
                delta[0] = 0.0
            np.clip(delta, (lo - guide).max(axis=0), (hi - guide).min(axis=0), out=delta)
        # the guide group's cost is an exact 9-dimensional quadratic in its offset under the
        # linear model, and its obstacle barrier takes the offsets too: without a control-cost
        # term no (K, T, nq) arrays for it
        fast = guide is not None and cfg.rollout == "linear" and cfg.control_cost == 0
        if guide is not None and not fast:
            np.add(delta[:, None, :], guide, out=U[nw:])  # (ng, 1, nq) + (T, nq) -> (ng, T, nq)

        # evaluate
        S = self._S
        barred = cost.obstacles is not None  # did the barrier act on any sample (unknown: yes)
        if cfg.rollout == "linear":
            if guide is not None:
                S[:nw] = cost.quadratic(U[:nw]) if nw > 0 else 0.0
                S[nw:] = cost.offset_costs(guide, delta)
            else:
                S[:] = cost.quadratic(U)
            if cost.obstacles is not None:  # the guide group as offsets (formed only when not fast)
                if guide is None:
                    bar = cost.obstacle_cost(U)
                else:
                    bar = (
                        cost.obstacle_cost(U, (nw,)) if not fast else cost.obstacle_cost(U[:nw], offsets=(guide, delta))
                    )
                # the trigger of the later iterations: the barrier acted on a sample of the guide
                # group (its neighbourhood is barred), or on any sample
                acted = bar[nw:] if guide is not None and cfg.refine_trigger == "guide" else bar
                barred = bool(acted.max() > 0)
                S += bar
        else:
            S[:] = self._nonlinear_cost(U, (q, x0, ref, sref, obs, P))
        if cfg.control_cost > 0:
            # gamma lambda sum_t (u_t - q)^T Sigma^-1 eps_t, eps = clamped sample - its centre
            v = ((nominal - q) * self._inv_var).reshape(-1)  # (T nq,)
            cc = Uf @ v
            cc[:nw] -= float(nominal.reshape(-1) @ v)
            if guide is not None:
                cc[nw:] -= float(guide.reshape(-1) @ v)
            S += (cfg.control_cost * cfg.temperature) * cc

        # importance weights and update
        s_min = float(S.min())
        wts = self._w
        np.subtract(S, s_min, out=wts)
        wts *= -1.0 / cfg.temperature
        np.exp(wts, out=wts)
        wts /= float(wts.sum())
        if fast and guide is not None:
            wg = wts[nw:]
            plan = (wts[:nw] @ Uf[:nw]).reshape(T, nq) if nw > 0 else np.zeros((T, nq))
            plan += float(wg.sum()) * guide + wg @ delta
        else:
            plan = (wts @ Uf).reshape(T, nq)
        np.clip(plan, lo, hi, out=plan)
        guide_weight = float(wts[nw:].sum()) if guide is not None else 0.0
        # later iterations only where the barrier acted on a (guide-group) sample: elsewhere the
        # objective is the quadratic whose bounded minimum the guide already is
        for _ in range(cfg.iterations - 1 if barred else 0):
            plan, wts = self._refine(plan, guide, nominal, lo, hi, (q, x0, ref, sref, obs, P))
        self._plan = plan
        cmd = plan[0].copy()

        # diagnostics (cheap: K-vectors and one (T, nq) prediction)
        ess = 1.0 / float(wts @ wts)
        nz = wts > 0
        entropy = float(-(wts[nz] @ np.log(wts[nz])))
        if cfg.rollout == "linear":
            pred_tip = x0[-1] + (plan - q) @ J[-3:].T
        else:
            pred_tip = self._backbone(plan, self.pps)[:, -1, :]
        self.info = StepInfo(
            cost=s_min,
            cost_min=s_min,
            cost_nominal=float(S[0]) if cfg.include_nominal and nw > 0 else float("nan"),
            ess=ess,
            entropy=entropy,
            t_step_s=time.perf_counter() - t_start,
            t_jacobian_s=t_jac,
            predicted_tip=pred_tip,
            guide_weight=guide_weight,
        )
        return cmd

    def _nonlinear_cost(self, U: np.ndarray, ctx: tuple[Any, ...]) -> np.ndarray:
        """Costs (k,) of ``U (k, T, nq)`` through the full batch kinematics (``rollout="nonlinear"``);
        ``ctx = (q, x0, ref, shape_ref, obstacles, P)`` of the step."""
        q, x0, ref, sref, obs, P = ctx
        k, T, nq = U.shape
        X = self._backbone(U.reshape(k * T, nq), self.pps).reshape(k, T, self.m, 3)
        S: np.ndarray = horizon_cost(
            U, q, X, ref, self._weights, shape_ref=sref, current_backbone=x0, obstacles=obs,
            q_rest=self._q_rest, posture_projector=P, points_per_segment=self.pps,
        )  # fmt: skip
        return S

    def _refine(
        self, plan: np.ndarray, guide: np.ndarray | None, nominal: np.ndarray, lo: np.ndarray, hi: np.ndarray, ctx: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        """One more sampling iteration around ``plan`` (``MPPIConfig.iterations``; the proposal is
        :func:`cwbc.control.mppi_refine.draw_refinement`), the same cost, the weighted mean."""
        cfg = self.config
        K, T, nq = min(cfg.refine_samples or cfg.samples, cfg.samples), cfg.horizon, self.spec.nq
        U = self._U[:K]
        sig = self._sigma
        nr = draw_refinement(
            self._rng, U, plan, guide, lo, hi, self._W, sig * cfg.refine_sigma_scale,
            sig * cfg.refine_nullspace, self._sigma_guide, ctx[5], int(round(K * cfg.refine_blend)),
        )  # fmt: skip
        if cfg.rollout == "linear":
            S = np.array(self._cost(U, (nr,) if nr < K else ()))
        else:
            S = self._nonlinear_cost(U, ctx)
        if cfg.control_cost > 0:  # eps measured from the plan, the centre of this iteration
            v = ((nominal - ctx[0]) * self._inv_var).reshape(-1)
            S += (cfg.control_cost * cfg.temperature) * ((U.reshape(K, -1) - plan.reshape(-1)) @ v)
        wts = np.exp(-(S - S.min()) / cfg.temperature)
        wts /= wts.sum()
        new = (wts @ U.reshape(K, T * nq)).reshape(T, nq)
        np.clip(new, lo, hi, out=new)
        return new, wts
