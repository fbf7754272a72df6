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
  ``points_per_segment`` (with the plain sum and 30 points, the paper's w_shape = 10
  regularizing toward the current shape outweighs the tip term, w_tip = 100, and the tip
  lags half-way behind a moving reference).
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
  actuation limits, where the tracking breaks down (on the circle reference: steady-state
  error 3-8 mm with the drift, 0.15 mm without).  A weak pull toward a rest actuation
  ``q_rest`` (the centre of the bounds) removes the drift.  It acts only in the null space
  of the tip Jacobian at the current actuation, ``P = I - Jtip^+ Jtip``, so to first order it
  never trades tip accuracy for posture (a plain ``||q_t - q_rest||^2`` left a 0.1-0.5 mm
  steady-state tip bias on non-redundant robots); on a 1-segment robot (3 actuations) P = 0.
  It applies only when no shape reference is given: a desired backbone already fixes the
  redundant directions, and a posture pull would fight it.
* **obstacle barrier.**  ``d`` is the signed distance of a backbone point to the obstacle
  surfaces (see :mod:`cwbc.control.obstacles`) and ``O_t`` the obstacles at step t.  The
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
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from scipy.linalg import get_lapack_funcs

from .obstacles import ObstacleSet

__all__ = [
    "CostWeights",
    "horizon_cost",
    "LinearizedCost",
    "obstacle_penalty",
    "validate_tip_ref",
    "validate_shape_ref",
    "tip_nullspace_projector",
]

_WEIGHT_FIELDS = ("w_tip", "w_shape", "w_u", "w_term", "w_obs", "clearance", "clearance_margin", "obstacle_ramp", "w_posture")
_SHAPING_FIELDS = ("tip_metric", "segment_shape_scale")
_ALL_FIELDS = _WEIGHT_FIELDS + _SHAPING_FIELDS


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
    tip_metric: Any = None
    segment_shape_scale: Any = None

    def __post_init__(self) -> None:
        for name in _WEIGHT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool):
                raise ValueError(f"{name} must be a number, got {value!r}")
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be a number, got {value!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {value!r}")
            if v < 0:
                raise ValueError(f"{name} must be >= 0 (weights cannot be negative), got {v}")
            object.__setattr__(self, name, v)
        if self.obstacle_ramp <= 0:
            raise ValueError(f"obstacle_ramp must be > 0 m, got {self.obstacle_ramp}")
        if self.tip_metric is not None:
            try:
                M = np.array(self.tip_metric, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"tip_metric must be a 3 x 3 matrix of numbers or None, got {self.tip_metric!r}") from None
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

    def replace(self, **changes: Any) -> "CostWeights":
        """A copy with some fields changed (validated); unknown names raise ``ValueError``."""
        unknown = set(changes) - set(_ALL_FIELDS)
        if unknown:
            raise ValueError(f"unknown weight(s) {sorted(unknown)}; accepted: {list(_ALL_FIELDS)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (TOML/JSON); the optional shaping fields only when set."""
        d: dict[str, Any] = {name: getattr(self, name) for name in _WEIGHT_FIELDS}
        if self.tip_metric is not None:
            d["tip_metric"] = [list(r) for r in self.tip_metric]
        if self.segment_shape_scale is not None:
            d["segment_shape_scale"] = list(self.segment_shape_scale)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "CostWeights":
        unknown = set(data) - set(_ALL_FIELDS)
        if unknown:
            raise ValueError(f"unknown weight(s) {sorted(unknown)}; accepted: {list(_ALL_FIELDS)}")
        return cls(**dict(data))


# ------------------------------------------------------------------------ validation
def validate_tip_ref(tip_ref: Any, T: int, name: str = "tip_ref") -> np.ndarray:
    """``tip_ref`` as a (T, 3) float array; a single point (3,) is held over the horizon."""
    try:
        r = np.asarray(tip_ref, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers with shape ({T}, 3) (metres)") from None
    if r.shape == (3,):
        r = np.broadcast_to(r, (T, 3))
    if r.shape != (T, 3):
        raise ValueError(
            f"{name} must have shape ({T}, 3) (one tip target per horizon step, metres) or (3,), "
            f"got shape {r.shape}"
        )
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{name} contains NaN or inf")
    return r


def validate_shape_ref(shape_ref: Any, T: int, m: int, name: str = "shape_ref") -> np.ndarray | None:
    """``shape_ref`` as a (T, m, 3) float array (an (m, 3) backbone is held over the horizon),
    or ``None``."""
    if shape_ref is None:
        return None
    try:
        r = np.asarray(shape_ref, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers with shape ({m}, 3) or ({T}, {m}, 3)") from None
    if r.shape == (m, 3):
        r = np.broadcast_to(r, (T, m, 3))
    if r.shape != (T, m, 3):
        raise ValueError(
            f"{name} must have shape ({m}, 3) or ({T}, {m}, 3) (backbone points as the controller's "
            f"points_per_segment gives them, metres), got shape {r.shape}"
        )
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{name} contains NaN or inf")
    return r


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
    U: Any,
    q_prev: Any,
    backbones: Any,
    tip_ref: Any,
    weights: CostWeights,
    shape_ref: Any = None,
    current_backbone: Any = None,
    obstacles: ObstacleSet | None = None,
    q_rest: Any = None,
    posture_projector: Any = None,
    points_per_segment: int | None = None,
    terms: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict[str, np.ndarray]]:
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
    obstacles : ObstacleSet, optional
        Batch shape () or (T,).
    q_rest : array (nq,), optional
        Posture reference of the ``w_posture`` term (default zeros).
    posture_projector : array (nq, nq), optional
        P of the posture term (default identity; the controllers pass the tip null-space
        projector at the current actuation, :func:`tip_nullspace_projector`).
    points_per_segment : int, optional
        Points per segment of the backbones; needed only with ``weights.segment_shape_scale``.
    terms : bool
        Also return the per-term costs, each (K,).

    Returns
    -------
    S : array (K,), and a dict of terms ``tip, shape, smooth, terminal, posture, obstacle``
    when ``terms=True``.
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
    if terms:
        return S, {
            "tip": c_tip,
            "shape": c_shape,
            "smooth": c_smooth,
            "terminal": c_term,
            "posture": c_post,
            "obstacle": c_obs,
        }
    return S


class LinearizedCost:
    """The objective under the first-order model ``x_t = x0 + J (q_t - q0)``, as a quadratic form.

    With ``D_t = q_t - q0`` every tracking term is ``||a_t + A D_t||^2 = ||a_t||^2 +
    2 (A^T a_t) . D_t + D_t^T A^T A D_t``, so the tip and shape terms of all K T rollout
    steps need only the nq x nq matrix ``H = w_tip Jtip^T Jtip + (w_shape/m) J^T J``, a
    (T, nq) linear term and a constant; the smoothness term is expanded the same way.  The
    (K, T, 3m) predicted backbones are never formed (except for obstacles, whose distances
    need the points).  The whole objective (without obstacles) is ``U^T A U + l . U + c`` in
    the flattened sequence ``U (T nq,)`` with a block-tridiagonal ``A``; :meth:`minimizer`
    solves for its minimum.

    ``LinearizedCost(K, T, nq, m)`` preallocates the work arrays; :meth:`update` takes the
    Jacobian and references of the current control step; :meth:`__call__` evaluates K
    candidates.  Equal to :func:`horizon_cost` on the explicit rollout ``x0 + J D`` up to
    round-off.
    """

    def __init__(self, K: int, T: int, nq: int, m: int) -> None:
        self.K, self.T, self.nq, self.m = int(K), int(T), int(nq), int(m)
        self.n_segments = self.nq // 3
        self._UH = np.empty((K * T, nq))
        self._S = np.empty(K)
        self._tmpK = np.empty(K)
        self._A = np.empty((T * nq, T * nq))
        self._smooth_key: float | None = None
        self._ready = False

    def update(
        self,
        J: np.ndarray,
        x0: np.ndarray,
        q0: np.ndarray,
        tip_ref: np.ndarray,
        weights: CostWeights,
        shape_ref: np.ndarray | None = None,
        q_prev: np.ndarray | None = None,
        obstacles: ObstacleSet | None = None,
        q_rest: np.ndarray | None = None,
        posture_projector: np.ndarray | None = None,
    ) -> None:
        """Set the linearization point and references.

        J (3m, nq) rows point by point; x0 (m, 3) backbone at q0 (nq,); tip_ref (T, 3);
        shape_ref None (= x0), (m, 3) or (T, m, 3); q_prev (nq,) the applied actuation
        (defaults to q0); obstacles with batch shape () or (T,), or None; q_rest (nq,) the
        posture reference (default zeros); posture_projector (nq, nq), default the tip
        null-space projector of J.  Inputs are trusted (validated by the caller).
        """
        T, m, nq = self.T, self.m, self.nq
        w = weights
        self.weights = w
        self.J = J
        self.x0 = x0
        self.q0 = q0
        q_prev = q0 if q_prev is None else q_prev
        self.q_prev = q_prev
        q_rest = np.zeros(nq) if q_rest is None else q_rest
        self.q_rest = q_rest
        Jt = J[-3:]  # tip rows
        a_tip = x0[-1] - tip_ref  # (T, 3)
        ws = w.w_shape / m
        M = w.tip_matrix()
        MJt = Jt if M is None else M @ Jt  # tip metric (symmetric)
        Ma = a_tip if M is None else a_tip @ M
        JtMJt = Jt.T @ MJt
        # tracking terms in D = U - q0:  D^T H D + 2 g_t . D + c
        H = w.w_tip * JtMJt
        g = w.w_tip * (a_tip @ MJt)  # (T, nq)
        c = w.w_tip * float(np.einsum("ti,ti->", a_tip, Ma))
        if ws > 0:
            if w.segment_shape_scale is None:
                Jw = J
            else:  # per-point multipliers on the rows of every point
                pps = m // self.n_segments
                Jw = J * np.repeat(w.point_scale(self.n_segments, pps), 3)[:, None]
            H = H + ws * (J.T @ Jw)
            if shape_ref is not None:
                a_sh = (x0 - shape_ref).reshape(T, 3 * m)  # (T, 3m)
                g = g + ws * (a_sh @ Jw)
                aw = a_sh if w.segment_shape_scale is None else a_sh * np.repeat(
                    w.point_scale(self.n_segments, m // self.n_segments), 3
                )
                c += ws * float(np.einsum("ti,ti->", a_sh, aw))
        Ht = w.w_term * JtMJt
        gt = w.w_term * (a_tip[-1] @ MJt)
        c += w.w_term * float(a_tip[-1] @ Ma[-1])
        # the same in U:  U_t^T H U_t + l_t . U_t  (+ terminal, + smoothness)
        Hq = H @ q0
        lin = 2.0 * (g - Hq)  # (T, nq)
        c += T * float(q0 @ Hq) - 2.0 * float(np.einsum("ti,i->", g, q0))
        lin[-1] += 2.0 * (gt - Ht @ q0)
        c += float(q0 @ Ht @ q0) - 2.0 * float(gt @ q0)
        wu = w.w_u
        # smoothness: wu [2 sum_t |U_t|^2 - |U_{T-1}|^2 + |q_prev|^2 - 2 q_prev.U_0 - 2 sum_t U_t.U_{t-1}]
        lin[0] -= 2.0 * wu * q_prev
        c += wu * float(q_prev @ q_prev)
        eye = np.eye(nq)
        wp = w.w_posture if shape_ref is None else 0.0  # a shape reference fixes the redundancy
        H_run = H + 2.0 * wu * eye
        if wp > 0:
            # posture in the tip null space: wp sum_t |P (U_t - q_rest)|^2, P symmetric idempotent
            P = tip_nullspace_projector(Jt) if posture_projector is None else posture_projector
            Pr = P @ q_rest
            H_run = H_run + wp * (P.T @ P)
            lin -= 2.0 * wp * (P.T @ Pr)
            c += T * wp * float(Pr @ Pr)
        self.H_run = H_run  # every step
        self.H_last = Ht - wu * eye  # added on the last step
        self.lin = lin.reshape(-1)
        self.const = c
        self.w_u = wu
        self.obstacles = None if obstacles is None or obstacles.is_empty or w.w_obs == 0 else obstacles
        self._ready = True

    def _assemble(self, out: np.ndarray) -> np.ndarray:
        """Write A (T nq, T nq) into ``out`` (C-contiguous) and return it."""
        T, nq = self.T, self.nq
        n = T * nq
        if self._smooth_key != self.w_u:
            off = np.eye(T, k=1) + np.eye(T, k=-1)
            self._smooth_off = np.kron(-self.w_u * off, np.eye(nq))
            self._smooth_key = self.w_u
        out[...] = self._smooth_off
        item = out.itemsize
        blocks = np.lib.stride_tricks.as_strided(
            out, shape=(T, nq, nq), strides=(nq * (n + 1) * item, n * item, item), writeable=True
        )
        blocks += self.H_run
        out[-nq:, -nq:] += self.H_last
        return out

    def hessian(self) -> np.ndarray:
        """The matrix A (T nq, T nq) of the quadratic ``U^T A U + l . U + c`` (no obstacles), a
        new array."""
        n = self.T * self.nq
        return self._assemble(np.empty((n, n)))

    def minimizer(
        self,
        center: np.ndarray,
        lo: np.ndarray | None = None,
        hi: np.ndarray | None = None,
        mu: float = 1e-9,
        iterations: int = 4,
    ) -> np.ndarray:
        """Minimum of the quadratic model (no obstacles) plus ``mu' ||U - center||^2``, (T, nq).

        ``mu' = mu * trace(A) / (T nq)`` only fixes directions the cost does not see (they stay
        at ``center``).  With bounds ``lo``, ``hi`` (T, nq) the box-constrained minimum is
        approached by a few projected-Newton (active-set) iterations: entries at a bound whose
        gradient points outward are fixed there and the others solved again; the result is
        always inside the box.
        """
        n = self.T * self.nq
        A = self._assemble(self._A)
        reg = mu * float(np.trace(A)) / n + 1e-300
        A.flat[:: n + 1] += reg
        b = reg * center.reshape(-1) - 0.5 * self.lin  # minimize x^T A x - 2 b^T x
        c, info = _potrf(A, lower=0, clean=1)
        if info != 0:  # not positive definite (only when the cost ignores some entries): lstsq
            y = np.linalg.lstsq(A, b, rcond=None)[0]
            if lo is not None and hi is not None:
                np.clip(y, lo.reshape(-1), hi.reshape(-1), out=y)
            return y.reshape(self.T, self.nq)
        y, _ = _potrs(c, b, lower=0)
        if lo is None or hi is None:
            return y.reshape(self.T, self.nq)
        lo = lo.reshape(-1)
        hi = hi.reshape(-1)
        x = y
        prev = None
        for _ in range(iterations):
            np.clip(x, lo, hi, out=x)
            g = A @ x - b  # half the gradient
            active = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
            if not active.any() or (prev is not None and np.array_equal(active, prev)):
                break
            prev = active
            free = ~active
            if not free.any():
                break
            rhs = b[free] - A[np.ix_(free, active)] @ x[active]
            x[free] = _spd_solve(A[np.ix_(free, free)], rhs)
        np.clip(x, lo, hi, out=x)
        return x.reshape(self.T, self.nq)

    def offset_costs(self, center: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Costs of the sequences ``center + delta_k`` (the same offset at every step) without
        forming them: ``S(c) + grad(c) . E delta + delta^T E^T A E delta`` with ``E = 1_T x I``,
        exact for the quadratic.  center (T, nq), delta (k, nq) -> (k,), obstacles ignored."""
        if not self._ready:
            raise RuntimeError("LinearizedCost.update must be called before evaluating")
        T, nq, wu = self.T, self.nq, self.w_u
        g = center
        Ag = g @ self.H_run  # (T, nq): A g block by block (A symmetric)
        Ag[-1] += g[-1] @ self.H_last
        if T > 1:
            Ag[1:] -= wu * g[:-1]
            Ag[:-1] -= wu * g[1:]
        lin = self.lin.reshape(T, nq)
        s0 = float(np.einsum("ti,ti->", g, Ag)) + float(np.einsum("ti,ti->", lin, g)) + self.const
        grad = (2.0 * Ag + lin).sum(axis=0)  # (nq,)
        M = T * self.H_run + self.H_last - (2.0 * (T - 1) * wu) * np.eye(nq)
        return s0 + delta @ grad + np.einsum("ki,ki->k", delta @ M, delta)

    def __call__(self, U: np.ndarray) -> np.ndarray:
        """Cost of candidates ``U (k, T, nq)`` (C-contiguous, k <= K) -> ``(k,)``.  The returned
        array is a work buffer, overwritten by the next call."""
        if not self._ready:
            raise RuntimeError("LinearizedCost.update must be called before evaluating")
        T, nq = self.T, self.nq
        K = U.shape[0]
        if K > self.K:
            raise ValueError(f"at most {self.K} candidates per call (allocated), got {K}")
        S, tmp = self._S[:K], self._tmpK[:K]
        Uf = U.reshape(K, T * nq)
        UH = self._UH[: K * T]
        np.matmul(U.reshape(K * T, nq), self.H_run, out=UH)
        np.einsum("kf,kf->k", Uf, UH.reshape(K, T * nq), out=S)
        S += Uf @ self.lin
        UL = U[:, -1, :]
        np.einsum("ki,ki->k", UL @ self.H_last, UL, out=tmp)
        S += tmp
        if self.w_u > 0 and T > 1:
            np.einsum("kf,kf->k", Uf[:, nq:], Uf[:, :-nq], out=tmp)
            tmp *= -2.0 * self.w_u
            S += tmp
        S += self.const
        if self.obstacles is not None:
            S += self.obstacle_cost(U)
        return S

    def backbones(self, U: np.ndarray) -> np.ndarray:
        """Predicted backbones ``x0 + J (U - q0)`` for actuations ``U (..., nq)`` -> ``(..., m, 3)``."""
        X = (U - self.q0) @ self.J.T
        X += self.x0.reshape(-1)
        return X.reshape(U.shape[:-1] + (self.m, 3))

    def candidate_points(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices of the backbone points that may come within the clearance.

        Every evaluated step ``q_t`` lies in the box ``[lo_t, hi_t]`` (each (T, nq); the
        elementwise range of the candidates), so under the linear model point i at step t lies
        within ``|J_i| h_t`` (interval arithmetic, per coordinate) of ``x0_i + J_i (c_t - q0)``,
        c_t and h_t the box centre and half-width.  Points whose ball stays farther than the
        clearance from the obstacles at every step cannot touch the barrier and are skipped:
        exact, not a heuristic.
        """
        T, m = self.T, self.m
        c = 0.5 * (lo + hi) - self.q0  # (T, nq)
        h = 0.5 * (hi - lo)  # (T, nq)
        centers = (self.x0.reshape(-1) + c @ self.J.T).reshape(T, m, 3)
        rad = np.sqrt(((h @ np.abs(self.J).T).reshape(T, m, 3) ** 2).sum(axis=-1))  # (T, m)
        d = self.obstacles._signed_distance(centers)  # (T, m)
        return np.flatnonzero((d - rad <= self.weights.clearance + self.weights.clearance_margin).any(axis=0))

    def obstacle_cost(self, U: np.ndarray) -> np.ndarray:
        """Barrier summed over the horizon for actuations ``U (k, T, nq)`` -> ``(k,)``.

        Only the points that can reach the clearance (:meth:`candidate_points`) are predicted.
        Sphere distances use ``|p|^2 - 2 p.c + |c|^2`` with ``p.c = x0.c + (J^T c) . D``: one
        (T k, nq) x (nq, 3m) product for ``|p|^2`` and one small batched product per sphere.
        """
        obs = self.obstacles
        idx = self.candidate_points(U.min(axis=0), U.max(axis=0))
        K, T, nq = U.shape[0], self.T, self.nq
        if idx.size == 0:
            return np.zeros(K)
        J3 = self.J.reshape(self.m, 3, nq)
        x0 = self.x0
        if idx.size < self.m:
            J3 = J3[idx]
            x0 = x0[idx]
        ms = J3.shape[0]
        Jf = J3.reshape(3 * ms, nq)
        Dt = np.ascontiguousarray(np.swapaxes(U, 0, 1))  # (T, k, nq)
        Dt -= self.q0
        X = Dt.reshape(T * K, nq) @ Jf.T  # (T k, 3 ms)
        X += x0.reshape(-1)
        if not isinstance(obs, ObstacleSet):  # any signed-distance function: on the predicted points
            dmin = obs._min_over_points(X.reshape(T, K, ms, 3))
            return obstacle_penalty(dmin, self.weights).sum(axis=0)
        dmin = np.full((T, K), np.inf)
        if obs.n_capsules:
            P = X.reshape(T, K, ms, 3).swapaxes(0, 1)  # (k, T, ms, 3) view
            np.minimum(dmin, obs._capsules_min_over_points(P).T, out=dmin)
        if obs.n_spheres:
            X2 = X * X
            pp = (X2[:, 0::3] + X2[:, 1::3] + X2[:, 2::3]).reshape(T, K, ms)
            c = obs.sphere_centers  # (ks, 3) or (T, ks, 3)
            moving = c.ndim == 3
            for j in range(obs.n_spheres):
                cj = c[:, j, :] if moving else c[j]  # (T, 3) or (3,)
                if moving:
                    G = np.einsum("mij,ti->tjm", J3, cj)  # (T, nq, ms)
                    base = np.einsum("mi,ti->tm", x0, cj)  # (T, ms)
                    pc = np.matmul(Dt, G)  # (T, k, ms)
                    pc += base[:, None, :]
                    cc = np.einsum("ti,ti->t", cj, cj)[:, None]
                else:
                    G = np.einsum("mij,i->jm", J3, cj)  # (nq, ms)
                    pc = (Dt.reshape(T * K, nq) @ G).reshape(T, K, ms)
                    pc += x0 @ cj
                    cc = float(cj @ cj)
                pc *= -2.0
                pc += pp
                d = pc.min(axis=-1)  # (T, k)
                d += cc
                np.maximum(d, 0.0, out=d)
                np.sqrt(d, out=d)
                d -= obs.sphere_radii[j]
                np.minimum(dmin, d, out=dmin)
        return obstacle_penalty(dmin, self.weights).sum(axis=0)


_posv = get_lapack_funcs("posv", dtype=np.float64)
_potrf = get_lapack_funcs("potrf", dtype=np.float64)
_potrs = get_lapack_funcs("potrs", dtype=np.float64)


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for a symmetric positive (semi)definite A (least squares if singular)."""
    _, x, info = _posv(A, b, lower=0, overwrite_a=0, overwrite_b=0)
    if info != 0:
        x = np.linalg.lstsq(A, b, rcond=None)[0]
    return x
