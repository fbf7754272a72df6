"""Whole-shape feedback: the controller's model corrected by the measured backbone.

A shape sensor (FBG fibre, electromagnetic trackers, the emulator's ``SHAPE`` frames) measures
every backbone point.  Offset-free MPC's constant-disturbance estimate turns that into a better
model: the offset ``d = x_measured - model(q)`` of every point is assumed constant over the
horizon, so the controller predicts with ``model(q') + d`` at any actuation ``q'`` (the
Jacobian stays the model's).  :class:`ShapeCorrectedModel` is that model (one implementation,
used by the bronchoscopy's assisted mode, ``cwbc simulate --shape-feedback`` and the hardware
loop); :class:`ShapeFeedback` wraps a controller that plans with one, so a loop that has a
measured shape offers it through :meth:`ShapeFeedback.observe_shape` (the :class:`ShapeSensing`
protocol) and a loop without one runs the controller unchanged.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ObstacleLike
from ..model import backbone as model_backbone
from ..robot import RobotSpec
from .interface import BackboneModel, ControlInfo, Controller

__all__ = ["ShapeCorrectedModel", "ShapeFeedback", "ShapeSensing", "check_feedback_gain", "DEFAULT_FEEDBACK_GAIN"]

#: Weight of a new shape measurement in the offset estimate, used by ``cwbc simulate``, ``cwbc
#: compare`` and ``cwbc run-robot`` (docs/concepts/controllers.md: on the Cosserat plant with
#: 20 ms lag, 0.5 is the best of 0.2 / 0.5 / 1 with 0.5 mm sensor noise, and within 0.13 mm of
#: the best without noise).
DEFAULT_FEEDBACK_GAIN = 0.5


def check_feedback_gain(gain: object) -> float:
    """``gain`` as a float; a clear error unless it is in (0, 1]."""
    g = float(gain) if isinstance(gain, (int, float, np.floating)) and not isinstance(gain, bool) else math.nan
    if not (math.isfinite(g) and 0.0 < g <= 1.0):
        raise ValueError(f"feedback gain must be in (0, 1] (weight of a new shape measurement), got {gain!r}")
    return g


class ShapeCorrectedModel:
    """A backbone model plus the offset of the measured backbone from it: offset-free MPC's
    constant-disturbance estimate, with the body's shape measured (shape sensing).

    spec : the robot (its limits are the ones a controller checks); base : the model corrected, an
    object with ``backbone(q (..., nq), points_per_segment)`` of the same geometry (segment
    lengths and tendon distances), e.g. a learned :class:`cwbc.learn.HybridModel` [None: the
    kinematic model]; gain : weight in (0, 1] of a new measurement in the offset estimate
    (``d <- d + gain (x_measured - base(q) - d)``, an exponential filter against sensor noise;
    1 keeps the last measurement only).

    :meth:`measure` updates the offset per sampling; :meth:`backbone` adds it to the base model
    at any actuation.  A drop-in ``model`` for :class:`cwbc.control.MPPI` and the body model of
    the bronchoscopy's safety filter."""

    def __init__(self, spec: RobotSpec, base: BackboneModel | None = None, gain: float = 1.0) -> None:
        self.spec = spec
        if base is not None:
            if not callable(getattr(base, "backbone", None)):
                raise ValueError(
                    "base model must have a backbone(q, points_per_segment) method (e.g. cwbc.learn.HybridModel)"
                )
            bspec = getattr(base, "spec", None)
            if bspec is not None:
                got = [(g.l0, g.d) for g in bspec.segments]
                want = [(g.l0, g.d) for g in spec.segments]
                if got != want:
                    raise ValueError(
                        f"the learned model describes another robot: segments (l0, d) {got}, "
                        f"the controlled robot has {want}"
                    )
        self.base = base
        self.gain = check_feedback_gain(gain)
        self.offset: dict[int, np.ndarray] = {}
        if callable(getattr(base, "backbone_and_jacobian", None)):  # e.g. cwbc.learn.FastHybrid
            self.backbone_and_jacobian = self._backbone_and_jacobian

    def _backbone_and_jacobian(self, q: ArrayLike, points_per_segment: int) -> tuple[np.ndarray, np.ndarray]:
        """The base model's backbone and Jacobian with the offset added (a constant offset leaves J)."""
        x, J = self.base.backbone_and_jacobian(np.asarray(q, dtype=float), points_per_segment)  # type: ignore[union-attr]
        d = self.offset.get(int(points_per_segment))
        return (x if d is None else x + d), J

    def _base(self, q: ArrayLike, pps: int) -> np.ndarray:
        if self.base is None:
            return model_backbone(self.spec, q, pps)
        return np.asarray(self.base.backbone(np.asarray(q, dtype=float), pps), dtype=float)

    def reset(self) -> None:
        """Forget the offset (a new trial)."""
        self.offset.clear()

    def measure(self, q: ArrayLike, x_measured: ArrayLike, pps: int) -> None:
        """Update the offset from the backbone ``x_measured`` (m, 3) measured at actuation ``q``."""
        x = np.asarray(x_measured, dtype=float)
        m = self.spec.n_segments * int(pps)
        if x.shape != (m, 3) or not np.all(np.isfinite(x)):
            raise ValueError(
                f"measured backbone must be ({m}, 3) finite points for {pps} points per segment, got shape {x.shape}"
            )
        seen = x - self._base(q, int(pps))
        prev = self.offset.get(int(pps))
        self.offset[int(pps)] = seen if (prev is None or self.gain == 1.0) else prev + self.gain * (seen - prev)

    def backbone(self, q: ArrayLike, points_per_segment: int) -> np.ndarray:
        x = self._base(q, points_per_segment)
        d = self.offset.get(int(points_per_segment))
        return x if d is None else x + d


@runtime_checkable
class ShapeSensing(Protocol):
    """A controller that takes the measured backbone after each step:
    ``observe_shape(q, backbone (m, 3))`` at the controller's own points per segment
    (``points_per_segment``)."""

    points_per_segment: int

    def observe_shape(self, q: np.ndarray, backbone: np.ndarray) -> None: ...


class ShapeFeedback:
    """A :class:`Controller` that plans with a :class:`ShapeCorrectedModel` and is told the
    measured shape after every step (:class:`ShapeSensing`).

    controller : the controller, built with ``model=corrected``; corrected : its model;
    points_per_segment : the sampling the controller plans with (the measured backbone must
    have ``n_segments * points_per_segment`` points).  ``config``, ``info`` and every other
    attribute are the wrapped controller's."""

    def __init__(self, controller: Controller, corrected: ShapeCorrectedModel, points_per_segment: int) -> None:
        if not isinstance(controller, Controller):
            raise ValueError(f"controller must be a cwbc.control.Controller, got {type(controller).__name__}")
        self.controller = controller
        self.corrected = corrected
        self.points_per_segment = int(points_per_segment)

    def __getattr__(self, name: str) -> Any:
        # config (dt, horizon, points per segment), set_weights, stats ...: the wrapped controller's
        if name in ("controller", "corrected", "points_per_segment"):
            raise AttributeError(name)
        return getattr(self.controller, name)

    @property
    def info(self) -> ControlInfo | None:
        return self.controller.info

    def reset(self, seed: int | None = None) -> None:
        self.corrected.reset()
        self.controller.reset(seed=seed)

    def step(
        self,
        q: ArrayLike,
        tip_ref: ArrayLike,
        shape_ref: ArrayLike | None = None,
        obstacles: ObstacleLike = None,
    ) -> np.ndarray:
        return self.controller.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)

    def observe_shape(self, q: np.ndarray, backbone: np.ndarray) -> None:
        self.corrected.measure(q, backbone, self.points_per_segment)
