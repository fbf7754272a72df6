"""The shape-aware whole-body objective over a horizon (Kasaei et al. 2025, eqs. objective and
obstacle constraint), vectorized over K sampled actuation sequences.

Notation: K samples, T horizon, nq actuation size, m backbone points.  A candidate is an
actuation sequence ``U = (q_0, ..., q_{T-1})``, shape (T, nq), applied one per control
step; ``x_t`` (m, 3) is the backbone and ``tip_t`` (3,) its last point after ``q_t``
is applied, and ``q_{-1}`` is the actuation applied now.  References are indexed the
same way: ``tip_ref[t]`` is the target of the tip after ``q_t`` (so ``tip_ref[0]`` is
the target of the command the controller returns now).

The cost of one candidate is

    S(U) = sum_{t=0}^{T-1} [ w_tip ||tip_t - tip_ref_t||^2
                             + (w_shape / m) ||x_t - x_ref_t||^2
                             + w_u ||q_t - q_{t-1}||^2
                             + w_posture ||P (q_t - q_rest)||^2
                             + phi(min_i d(x_{t,i}, O_t)) ]
           + w_term ||tip_{T-1} - tip_ref_{T-1}||^2

* **optional shaping (for a task manager).**  ``tip_metric`` M replaces ``|e|^2`` of the tip
  terms by ``e^T M e`` (directional modes) and ``segment_shape_scale`` multiplies the shape term
  of each segment's points (relax or stiffen segments); both default to the plain formula.
* **shape term, per point.**  The paper writes ``w_shape ||x_t - x_ref_t||^2`` with x
  the stacked backbone; we divide by the number of points m, i.e. ``w_shape`` weighs the
  *mean* squared point distance, so a weight means the same thing at any
  ``points_per_segment`` (with the plain sum the shape term grows with the sampling and
  outweighs the tip term: see ``docs/concepts/control-notes.md``).
* **shape reference.**  ``x_ref`` is a desired backbone, (m, 3) (held over the horizon) or
  (T, m, 3), or ``None``: the backbone at the current actuation (regularization, "do not
  deform more than needed").
* **terminal term.**  The terminal tip term is added on the last step of the horizon;
  ``w_term`` defaults to 100 (= ``w_tip``): the last predicted tip counts double, which pulls
  the plan toward the reference at the end of the horizon without dominating the running
  cost.  The paper gives no value.
* **posture term (our addition).**  The robot is redundant (nq = 9 actuations for a 3-D
  tip).  The paper's objective only penalizes *changes* (shape relative to the current one,
  actuation relative to the previous one), so on a periodic reference the configuration
  drifts along the redundant directions from one period to the next until it runs into the
  actuation limits, where the tracking breaks down.  A weak pull toward a rest actuation
  ``q_rest`` (the centre of the bounds) removes the drift.  It acts only in the null space
  of the tip Jacobian at the current actuation, ``P = I - Jtip^+ Jtip``, so to first order it
  never trades tip accuracy for posture; on a 1-segment robot (3 actuations) P = 0.
  It applies only when no shape reference is given: a desired backbone already fixes the
  redundant directions, and a posture pull would fight it.
* **obstacle barrier.**  ``d`` is the signed distance of a backbone point to the obstacle
  surfaces (see :mod:`cwbc.geometry`) and ``O_t`` the obstacles at step t.  The
  paper imposes ``w_obs = 1e5`` "whenever any backbone point is within the clearance"; we
  apply the barrier to the smallest distance over the points of a step, ``v = clearance -
  min_i d_{t,i}``:

      phi = w_obs * (1 + v / obstacle_ramp)   if v > 0,   0 otherwise,

  a step of ``w_obs`` plus a linear ramp (another ``w_obs`` per ``obstacle_ramp`` metres of
  violation), so that when every sample violates, the least violating one wins.  With the
  MPPI temperature of 1e-3 any violating sample gets zero weight as soon as one does not.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ObstacleSet, SDFObstacle
from .screening import linear_min_distance, point_gains
from .validation import validate_number, validate_shape_ref, validate_tip_ref

__all__ = [
    "CostWeights",
    "horizon_cost",
    "obstacle_penalty",
    "linear_min_distance",
    "point_gains",
    "tip_nullspace_projector",
]

#: The numeric fields of :class:`CostWeights` (what the task manager blends between modes).
WEIGHT_FIELDS = (
    "w_tip",
    "w_shape",
    "w_u",
    "w_term",
    "w_obs",
    "clearance",
    "clearance_margin",
    "obstacle_ramp",
    "w_posture",
)
_SHAPING_FIELDS = ("tip_metric", "segment_shape_scale")
_ALL_FIELDS = WEIGHT_FIELDS + _SHAPING_FIELDS


@dataclass(frozen=True)
class CostWeights:
    """Weights of the whole-body objective (see the module docstring for the formula).

    Parameters
    ----------
    w_tip : float
        Running tip-tracking weight, 1/m^2 (paper: 100).
    w_shape : float
        Weight of the mean squared backbone-point distance to the shape reference, 1/m^2
        (paper: 10).
    w_u : float
        Actuation smoothness weight on ``||q_t - q_{t-1}||^2``, 1/m^2 (paper: 10).
    w_term : float
        Terminal tip weight on the last step of the horizon, 1/m^2 (our choice: 100).
    w_obs : float
        Obstacle barrier height (paper: 1e5).
    clearance : float
        Distance from the obstacle surfaces below which the barrier applies, m (paper: 0.02).
    clearance_margin : float
        Safety margin the barrier adds to ``clearance``, m (default 0.001).  The cost sees the
        body only at its cost points (5-8 mm apart) and through the linear model; a body point
        between two cost points can be ~0.3 mm closer to a 1 cm sphere than both of them.
        The barrier acts below ``clearance + clearance_margin`` so the whole body keeps
        ``clearance`` (which is what the simulation measures, on a dense backbone).
    obstacle_ramp : float
        Violation depth that adds another ``w_obs``, m (> 0).
    w_posture : float
        Weight of ``||P (q_t - q_rest)||^2``, 1/m^2 (our addition, default 1; 0 disables), with
        ``q_rest`` the centre of the actuation bounds (the straight robot for symmetric limits)
        and P the tip null-space projector at the current actuation; only used when the step
        has no shape reference.
    tip_metric : None or 3 x 3 nested sequence
        Symmetric positive semi-definite M of the tip terms, ``e^T M e`` instead of ``|e|^2``
        (world frame; None = identity).  For a task manager's directional modes: e.g.
        ``M = a d d^T + b (I - d d^T)`` weighs errors along the unit direction d by a and across
        it by b.
    segment_shape_scale : None or sequence of floats >= 0
        Multiplier of the shape term for the points of each segment, base first (None = 1 for
        all); its length must equal the robot's number of segments (checked when used).  For
        relaxing (0) or stiffening (> 1) chosen segments.

    All weights must be finite and >= 0.  ``dataclasses.replace`` (or :meth:`replace`)
    makes a modified copy, validated again.
    """

    w_tip: float = 100.0
    w_shape: float = 10.0
    w_u: float = 10.0
    w_term: float = 100.0
    w_obs: float = 1e5
    clearance: float = 0.02
    clearance_margin: float = 0.001
    obstacle_ramp: float = 0.01
    w_posture: float = 1.0
    tip_metric: Sequence[Sequence[float]] | None = None  # 3 x 3 (any array-like); stored as 3 row tuples
    segment_shape_scale: Sequence[float] | None = None  # stored as a tuple

    def __post_init__(self) -> None:
        for name in WEIGHT_FIELDS:
            v = validate_number(getattr(self, name), name)
            if v < 0:
                raise ValueError(f"{name} must be >= 0 (weights cannot be negative), got {v}")
            object.__setattr__(self, name, v)
        if self.obstacle_ramp <= 0:
            raise ValueError(f"obstacle_ramp must be > 0 m, got {self.obstacle_ramp}")
        if self.tip_metric is not None:
            try:
                M = np.array(self.tip_metric, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(
                    f"tip_metric must be a 3 x 3 matrix of numbers or None, got {self.tip_metric!r}"
                ) from None
            if M.shape != (3, 3) or not np.all(np.isfinite(M)):
                raise ValueError(f"tip_metric must be a finite 3 x 3 matrix or None, got shape {M.shape}")
            scale = max(float(np.abs(M).max()), 1e-300)
            if np.abs(M - M.T).max() > 1e-12 * scale:
                raise ValueError("tip_metric must be symmetric (M == M^T)")
            if np.linalg.eigvalsh(M).min() < -1e-12 * scale:
                raise ValueError("tip_metric must be positive semi-definite (no negative eigenvalue)")
            object.__setattr__(self, "tip_metric", tuple(tuple(float(v) for v in row) for row in M))
        if self.segment_shape_scale is not None:
            try:
                sc = tuple(float(v) for v in self.segment_shape_scale)
            except (TypeError, ValueError):
                raise ValueError(
                    f"segment_shape_scale must be a sequence of numbers (one per segment) or None, "
                    f"got {self.segment_shape_scale!r}"
                ) from None
            if not sc or not all(math.isfinite(v) and v >= 0 for v in sc):
                raise ValueError(f"segment_shape_scale entries must be finite and >= 0, got {sc}")
            object.__setattr__(self, "segment_shape_scale", sc)

    def tip_matrix(self) -> np.ndarray | None:
        """``tip_metric`` as a (3, 3) array, or None (identity)."""
        return None if self.tip_metric is None else np.array(self.tip_metric)

    def point_scale(self, n_segments: int, points_per_segment: int) -> np.ndarray | None:
        """Per-point shape multipliers (m,) from ``segment_shape_scale``, or None (all 1)."""
        if self.segment_shape_scale is None:
            return None
        if len(self.segment_shape_scale) != n_segments:
            raise ValueError(
                f"segment_shape_scale has {len(self.segment_shape_scale)} entries; the robot has "
                f"{n_segments} segments (give one multiplier per segment, base first)"
            )
        return np.repeat(np.asarray(self.segment_shape_scale, dtype=float), points_per_segment)

    def replace(self, **changes: Any) -> CostWeights:
        """A copy with some fields changed (validated); unknown names raise ``ValueError``."""
        unknown = set(changes) - set(_ALL_FIELDS)
        if unknown:
            raise ValueError(f"unknown weight(s) {sorted(unknown)}; accepted: {list(_ALL_FIELDS)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (TOML/JSON); the optional shaping fields only when set."""
        d: dict[str, Any] = {name: getattr(self, name) for name in WEIGHT_FIELDS}
        if self.tip_metric is not None:
            d["tip_metric"] = [list(r) for r in self.tip_metric]
        if self.segment_shape_scale is not None:
            d["segment_shape_scale"] = list(self.segment_shape_scale)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CostWeights:
        unknown = set(data) - set(_ALL_FIELDS)
        if unknown:
            raise ValueError(f"unknown weight(s) {sorted(unknown)}; accepted: {list(_ALL_FIELDS)}")
        return cls(**dict(data))


# ------------------------------------------------------------------------- the terms
def tip_nullspace_projector(J_tip: np.ndarray, rcond: float = 1e-10) -> np.ndarray:
    """Orthogonal projector (nq, nq) onto the null space of the tip Jacobian ``J_tip (3, nq)``:
    ``P = I - J_tip^+ J_tip`` (directions that do not move the tip to first order)."""
    nq = J_tip.shape[1]
    G = J_tip @ J_tip.T
    scale = float(np.trace(G)) / 3.0
    if scale > 0 and np.linalg.det(G) > (rcond * scale) ** 3:
        return np.eye(nq) - J_tip.T @ np.linalg.solve(G, J_tip)
    return np.eye(nq) - np.linalg.pinv(J_tip, rcond=rcond) @ J_tip


def obstacle_penalty(dmin: np.ndarray, weights: CostWeights) -> np.ndarray:
    """Barrier ``phi`` on the smallest signed distance of each step, ``dmin (...)`` -> ``(...)``."""
    v = (weights.clearance + weights.clearance_margin) - dmin
    return np.where(v > 0, weights.w_obs * (1.0 + v / weights.obstacle_ramp), 0.0)


def horizon_cost(
    U: ArrayLike,
    q_prev: ArrayLike,
    backbones: ArrayLike,
    tip_ref: ArrayLike,
    weights: CostWeights,
    shape_ref: ArrayLike | None = None,
    current_backbone: ArrayLike | None = None,
    obstacles: ObstacleSet | SDFObstacle | None = None,
    q_rest: ArrayLike | None = None,
    posture_projector: ArrayLike | None = None,
    points_per_segment: int | None = None,
    terms: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Evaluate the objective directly from rolled-out backbones.

    Parameters
    ----------
    U : array (K, T, nq)
        Candidate actuation sequences, metres.
    q_prev : array (nq,)
        The actuation applied now (``q_{-1}`` of the smoothness term).
    backbones : array (K, T, m, 3)
        Backbone after each ``q_t``; the tip is the last point.
    tip_ref : array (T, 3)
    weights : CostWeights
    shape_ref : None, array (m, 3) or (T, m, 3)
        ``None`` regularizes toward ``current_backbone``.
    current_backbone : array (m, 3)
        Backbone at ``q_prev``; required when ``shape_ref`` is None and ``w_shape > 0``.
    obstacles : ObstacleSet (batch shape () or (T,)) or SDFObstacle, optional
    q_rest : array (nq,), optional
        Posture reference of the ``w_posture`` term (default zeros).
    posture_projector : array (nq, nq), optional
        P of the posture term (default identity; the controllers pass the tip null-space
        projector at the current actuation, :func:`tip_nullspace_projector`).
    points_per_segment : int, optional
        Points per segment of the backbones; needed only with ``weights.segment_shape_scale``.
    terms : dict, optional
        Filled with the per-term costs, each (K,), by name: ``tip, shape, smooth, terminal,
        posture, obstacle`` (they sum to S).

    Returns
    -------
    S : array (K,)
    """
    U = np.asarray(U, dtype=float)
    X = np.asarray(backbones, dtype=float)
    if U.ndim != 3 or X.ndim != 4 or X.shape[:2] != U.shape[:2] or X.shape[-1] != 3:
        raise ValueError(f"U must be (K, T, nq) and backbones (K, T, m, 3); got {U.shape} and {X.shape}")
    K, T, nq = U.shape
    m = X.shape[2]
    ref = validate_tip_ref(tip_ref, T)
    sref = validate_shape_ref(shape_ref, T, m)
    q_prev = np.asarray(q_prev, dtype=float).reshape(nq)
    tip = X[:, :, -1, :]
    e = tip - ref
    M = weights.tip_matrix()
    Me = e if M is None else e @ M  # M symmetric
    c_tip = weights.w_tip * np.einsum("kti,kti->k", e, Me)
    c_term = weights.w_term * np.einsum("ki,ki->k", e[:, -1], Me[:, -1])
    if weights.w_shape > 0:
        if sref is None:
            if current_backbone is None:
                raise ValueError("current_backbone (m, 3) is required when shape_ref is None")
            sref = np.broadcast_to(np.asarray(current_backbone, dtype=float), (T, m, 3))
        r = X - sref
        sq = np.einsum("ktij,ktij->kti", r, r)  # (K, T, m)
        if weights.segment_shape_scale is not None:
            if points_per_segment is None or m % int(points_per_segment):
                raise ValueError("points_per_segment (dividing m) is required with weights.segment_shape_scale")
            pps = int(points_per_segment)
            sq = sq * weights.point_scale(m // pps, pps)
        c_shape = (weights.w_shape / m) * sq.sum(axis=(1, 2))
    else:
        c_shape = np.zeros(K)
    dU = np.diff(U, axis=1, prepend=np.broadcast_to(q_prev, (K, 1, nq)))
    c_smooth = weights.w_u * np.einsum("kti,kti->k", dU, dU)
    q_rest = np.zeros(nq) if q_rest is None else np.asarray(q_rest, dtype=float).reshape(nq)
    dR = U - q_rest
    if posture_projector is not None:
        dR = dR @ np.asarray(posture_projector, dtype=float).T
    wp = weights.w_posture if shape_ref is None else 0.0  # a shape reference fixes the redundancy
    c_post = wp * np.einsum("kti,kti->k", dR, dR)
    if obstacles is not None and not obstacles.is_empty:
        dmin = obstacles._min_over_points(X)  # (K, T)
        c_obs = obstacle_penalty(dmin, weights).sum(axis=-1)
    else:
        c_obs = np.zeros(K)
    S = c_tip + c_shape + c_smooth + c_term + c_post + c_obs
    if terms is not None:
        terms.update(tip=c_tip, shape=c_shape, smooth=c_smooth, terminal=c_term, posture=c_post, obstacle=c_obs)
    return S
