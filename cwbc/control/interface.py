"""The controller interface every controller of :mod:`cwbc.control` implements.

Shapes: T horizon, nq actuation size, m backbone points (``m = n_segments *
points_per_segment`` of the controller).

A controller is anything with

* ``reset(seed=None)``: forget the warm start and restart the random stream (``seed`` None:
  the controller's configured seed; deterministic controllers accept and check it);
* ``step(q, tip_ref, shape_ref=None, obstacles=None) -> q_next``: one control step from the
  actuation ``q (nq,)`` applied now toward the tip references ``tip_ref`` ((T, 3), or (3,)
  held over the horizon), the optional backbone reference ``shape_ref`` ((m, 3) or
  (T, m, 3)) and obstacles; the command ``q_next (nq,)`` is inside the controller's
  bounds;
* ``info``: a :class:`ControlInfo` describing the last step (None before the first step and
  after a reset).  Each controller's info is a subclass with its own diagnostics.

:class:`Controller` is a runtime-checkable :class:`typing.Protocol`: ``isinstance(c,
Controller)`` checks that ``c`` has the three members, so callers never probe with
``hasattr``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ObstacleLike
from ..robot import RobotSpec
from .costs import CostWeights
from .validation import validate_bounds, validate_instance

__all__ = ["ControlInfo", "Controller", "BackboneModel"]


@dataclass(frozen=True, kw_only=True)
class ControlInfo:
    """What every controller reports about its last step.

    t_step_s : float
        Wall time of the whole step, s.
    cost : float
        The controller's objective at the command it chose (its own units; NaN when the
        controller has no objective).
    status : str
        ``"ok"``, or the status the solver returned.
    """

    t_step_s: float
    cost: float = math.nan
    status: str = "ok"


@runtime_checkable
class Controller(Protocol):
    """The controller protocol (see the module docstring).

    ``step(q (nq,), tip_ref (T, 3) or (3,), shape_ref None | (m, 3) | (T, m, 3), obstacles)
    -> (nq,)`` inside the bounds; ``reset(seed=None)``; ``info``: :class:`ControlInfo` of the
    last step or None.
    """

    @property
    def info(self) -> ControlInfo | None:
        """The last step's diagnostics (a :class:`ControlInfo` subclass), None before the first step."""
        ...

    def reset(self, seed: int | None = None) -> None: ...

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray: ...


class BackboneModel(Protocol):
    """A batch backbone model a controller can plan with instead of the kinematic one (e.g.
    :class:`cwbc.learn.HybridModel`): ``backbone(q (..., nq), points_per_segment) -> (..., m, 3)``."""

    def backbone(self, q: np.ndarray, points_per_segment: int, /) -> np.ndarray: ...


class _Bounds:
    """Run-time actuation bounds of a controller, inside the robot's hardware limits.

    The controller calls :meth:`_init_bounds` once (bounds = the robot's limits) and clamps its
    commands into ``self._lo``, ``self._hi``; :meth:`_bounds_changed` is its hook to update what
    depends on them."""

    spec: RobotSpec
    _lo: np.ndarray
    _hi: np.ndarray

    def _init_bounds(self) -> None:
        self._lo = np.array(self.spec.q_min, dtype=float)
        self._hi = np.array(self.spec.q_max, dtype=float)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Run-time actuation bounds ``(q_min, q_max)``, each (nq,) (copies)."""
        return self._lo.copy(), self._hi.copy()

    def set_bounds(self, q_min: ArrayLike | None = None, q_max: ArrayLike | None = None) -> None:
        """Narrow the actuation bounds at run time (``None`` = the robot's limit on that side).

        Both must be (nq,), finite, ``q_min <= q_max`` (equal freezes an entry), and inside the
        robot's hardware limits; otherwise ``ValueError`` (:func:`~cwbc.control.validation.validate_bounds`).
        Takes effect at the next step, warm start kept (clamped into the new bounds).  Commands
        are clamped into the bounds, so a command can jump when the current actuation lies
        outside the new bounds (rate limiting is the caller's job, e.g. a task manager's).
        """
        self._lo, self._hi = validate_bounds(self.spec, q_min, q_max)
        self._bounds_changed()

    def _bounds_changed(self) -> None:
        """Called after the bounds changed (nothing to do by default)."""


class _Weights:
    """Run-time cost weights of a horizon controller (``self._weights``, points_per_segment
    ``self.pps``)."""

    spec: RobotSpec
    pps: int
    _weights: CostWeights

    @property
    def weights(self) -> CostWeights:
        """The cost weights in use."""
        return self._weights

    def set_weights(self, weights: CostWeights | None = None, **changes: Any) -> CostWeights:
        """Replace the cost weights (a :class:`~cwbc.control.CostWeights`) or change some of them
        by name (``set_weights(w_tip=200, clearance=0.03)``); validated; takes effect at the next
        step without a rebuild.  Returns the weights now in use."""
        if weights is not None:
            validate_instance(weights, CostWeights, "weights")
        new = weights if weights is not None else self._weights
        if changes:
            new = new.replace(**changes)
        new.point_scale(self.spec.n_segments, self.pps)  # segment_shape_scale must match the robot
        self._weights = new
        return new
