"""The comparison study's baselines (Kasaei et al. 2025, "Comparison Study"), each a
:class:`~cwbc.control.Controller`.

* :class:`JacobianPD` -- a tip-only PD controller on the tip Jacobian with damped least squares
  (the paper's PD-control baseline).  It cannot regulate shape and ignores obstacles.
* :func:`tip_mppi` / :class:`TipMPPI` -- MPPI with the tip terms only (tip, terminal, actuation
  smoothness; no shape, posture or obstacle term), like the earlier Neural-ODE MPPI.
* :class:`~cwbc.control.policy.LearnedPolicy` -- an end-to-end learned shape-aware controller
  in the style of the paper's strongest baseline, trained by
  :func:`~cwbc.control.policy.train_policy` (in :mod:`cwbc.control.policy`; its names are
  importable from here too).

Shapes: T horizon, nq actuation size, m backbone points.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._checks import bounded, flag, validate_fields
from ..geometry import ObstacleLike
from ..model.symbolic import symbolic_model
from ..robot import RobotSpec
from .costs import CostWeights
from .interface import BackboneModel, ControlInfo, _Bounds
from .mppi import MPPI, MPPIConfig
from .policy import LearnedPolicy, PolicyConfig, PolicyTraining, load_policy, train_policy
from .validation import validate_instance, validate_q, validate_seed, validate_tip_ref

__all__ = [
    "PDConfig",
    "JacobianPD",
    "PDStepInfo",
    "TipMPPI",
    "tip_mppi",
    "tip_only_weights",
    "PolicyConfig",
    "LearnedPolicy",
    "PolicyTraining",
    "train_policy",
    "load_policy",
]


@dataclass(frozen=True, kw_only=True)
class PDStepInfo(ControlInfo):
    """Diagnostics of the last :meth:`JacobianPD.step`: tip_error_m, the tip error the step
    corrected (m); no cost (the PD has no objective)."""

    tip_error_m: float


# ------------------------------------------------------------------------------ PD
@dataclass(frozen=True)
class PDConfig:
    """Settings of :class:`JacobianPD`.

    kp : proportional gain, 1/s (the fraction of the tip error corrected per step is kp dt).
    kd : derivative gain (dimensionless: it multiplies the change of the error between steps).
    damping : lambda of the damped least squares ``J^T (J J^T + lambda^2 I)^-1`` (J in m/m).
    max_step : largest actuation change per step and entry, m (None: only the limits).
    feedforward : add the reference's own motion ``tip_ref[1] - tip_ref[0]`` (when T > 1).
    dt : control period, s.  horizon : reference samples the runner hands over (T).
    points_per_segment : only for the runner's shape reference (the PD ignores shape).
    """

    kp: float = bounded(16.0, gt=0)
    kd: float = bounded(0.1, ge=0)
    damping: float = bounded(0.5, gt=0)
    max_step: float | None = bounded(2e-3, gt=0, optional=True)
    feedforward: bool = flag(True)
    dt: float = bounded(0.05, gt=0)
    horizon: int = bounded(10, ge=1, integer=True)
    points_per_segment: int = bounded(10, ge=1, integer=True)
    seed: int = 0

    def __post_init__(self) -> None:
        validate_fields(self)


class JacobianPD(_Bounds):
    """Tip-only PD control with damped least squares on the exact tip Jacobian.

    Each step: ``e = tip_ref[0] - tip(q)``, ``v = kp dt e + kd (e - e_prev) (+ feedforward)``,
    ``dq = J^T (J J^T + lambda^2 I)^-1 v``, limited to ``max_step`` per entry and clipped into
    the bounds.  Shape references and obstacles are accepted and ignored (that is the point of
    the baseline).  :attr:`info` is a :class:`PDStepInfo`.
    """

    def __init__(self, spec: RobotSpec, config: PDConfig | None = None) -> None:
        validate_instance(spec, RobotSpec, "spec")
        config = PDConfig() if config is None else config
        validate_instance(config, PDConfig, "config")
        self.spec, self.config = spec, config
        self._model = symbolic_model(spec, 1)  # tip only: one point per segment, the last is the tip
        self._init_bounds()
        self.info: PDStepInfo | None = None
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Forget the previous tip error (the PD is deterministic: ``seed`` is checked and unused)."""
        if seed is not None:
            validate_seed(seed)
        self._e_prev: np.ndarray | None = None
        self.info = None

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        q = validate_q(self.spec, q)
        ref = validate_tip_ref(tip_ref, None)
        cfg = self.config
        p = np.asarray(self._model.backbone(q)).reshape(-1)[-3:]
        J = np.asarray(self._model.jacobian(q))[-3:]
        e = ref[0] - p
        v = cfg.kp * cfg.dt * e
        if self._e_prev is not None:
            v = v + cfg.kd * (e - self._e_prev)
        if cfg.feedforward and ref.shape[0] > 1:
            v = v + (ref[1] - ref[0])
        self._e_prev = e
        G = J @ J.T + cfg.damping**2 * np.eye(3)
        dq = J.T @ np.linalg.solve(G, v)
        if cfg.max_step is not None:
            dq = np.clip(dq, -cfg.max_step, cfg.max_step)
        cmd = np.clip(q + dq, self._lo, self._hi)
        self.info = PDStepInfo(t_step_s=time.perf_counter() - t0, tip_error_m=float(np.linalg.norm(e)))
        return cmd


# ------------------------------------------------------------------------- tip MPPI
def tip_only_weights(weights: CostWeights | None = None) -> CostWeights:
    """The weights with every non-tip term off: ``w_shape = w_posture = w_obs = 0`` (tip,
    terminal and actuation smoothness kept)."""
    w = CostWeights() if weights is None else weights
    return w.replace(w_shape=0.0, w_posture=0.0, w_obs=0.0, segment_shape_scale=None)


class TipMPPI(MPPI):
    """MPPI with the tip terms only (see :func:`tip_only_weights`); it drops the shape reference
    and the obstacles it is given, like a tip-centric controller would."""

    def __init__(
        self,
        spec: RobotSpec,
        config: MPPIConfig | None = None,
        weights: CostWeights | None = None,
        model: BackboneModel | None = None,
    ):
        super().__init__(spec, config, tip_only_weights(weights), model=model)

    def set_weights(self, weights: CostWeights | None = None, **changes: Any) -> CostWeights:
        new = weights if weights is not None else self.weights
        if changes:
            new = new.replace(**changes)
        return super().set_weights(tip_only_weights(new))

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        return super().step(q, tip_ref, shape_ref=None, obstacles=None)


def tip_mppi(spec: RobotSpec, config: MPPIConfig | None = None, weights: CostWeights | None = None) -> TipMPPI:
    """A :class:`TipMPPI` (the tip-only MPPI baseline)."""
    return TipMPPI(spec, config, weights)
