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


#: Slack (m) of the screening in :func:`linear_min_distance`: a pair is skipped only when its
#: distance provably exceeds the barrier's threshold by more than this, far above the rounding
#: of the distances (~1e-17 m) and far below any clearance that matters.
SCREEN_SLACK = 1e-9


def point_gains(J: np.ndarray) -> np.ndarray:
    """Spectral norms ``||J_i||_2`` of the point blocks of ``J (3m, nq)`` -> ``(m,)``: the most a
    point moves per metre of actuation change, ``|J_i v| <= ||J_i||_2 |v|``."""
    J3 = J.reshape(-1, 3, J.shape[1])
    G = J3 @ J3.transpose(0, 2, 1)  # (m, 3, 3)
    return np.sqrt(np.maximum(np.linalg.eigvalsh(G)[:, -1], 0.0))


def linear_min_distance(
    U: np.ndarray,
    x0: np.ndarray,
    J: np.ndarray,
    q0: np.ndarray,
    obstacles: ObstacleSet | SDFObstacle,
    threshold: float,
    gains: np.ndarray | None = None,
    groups: Sequence[int] = (),
    offsets: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Smallest signed distance over the backbone points at every step of candidates ``U (k, T,
    nq)`` (and of ``offsets``, see below) under the first-order model ``x_i = x0_i + J_i (u - q0)``, where it matters for a
    barrier that acts below ``threshold``: ``(T, k)``, exact wherever the true value is at most
    ``threshold + SCREEN_SLACK``, and a value above ``threshold`` (``+inf`` for a step with no
    point near) elsewhere, so ``obstacle_penalty`` of it is the barrier of the true distances.

    x0 (m, 3) backbone at q0 (nq,); J (3m, nq) point by point; obstacles: an ObstacleSet (batch
    shape () or (T,)) or an SDFObstacle (its points are passed as ``(T, n, 3)``, the horizon
    first); gains (m,): :func:`point_gains` of J (computed when None); groups: indices that split
    the candidates into groups sampled around different centres (e.g. MPPI's shifted plan and
    its guide), screened apart; the value does not depend on them.  offsets: ``(center (T, nq),
    delta (n, nq))``, n more candidates ``center + delta_k`` (one offset for the whole horizon,
    like MPPI's guide group) appended after U's as one more group, without forming them; the
    result is then ``(T, k + n)``.

    Screening (exact, no heuristic): the obstacle distance ``d_0`` is evaluated once per step at
    the backbone of ``c0_t``, the centre of the box of the largest group.  Point i of a candidate
    of a group with box centre ``c_t`` lies within ``|J_i (c_t - c0_t)| + g_i e_kt`` of that
    backbone point (``g_i = ||J_i||_2``, ``e_kt = |U_kt - c_t|``), so its distance is at least
    ``d_0 - L (|J_i (c_t - c0_t)| + g_i e_kt)`` (L = 1 for spheres and capsules,
    ``obstacles.lipschitz`` for a field).  Exact distances are evaluated only for the (step,
    candidate) rows and (point, obstacle) pairs this bound cannot clear, with one batched product
    ``(T, 3 pairs, nq) x (T, nq, rows)`` per group and one call of the field for all groups.
    """
    k1, T, nq = U.shape
    m = x0.shape[0]
    J3 = J.reshape(m, 3, nq)
    if gains is None:
        gains = point_gains(J)
    edges = [0, *sorted({int(g) for g in groups if 0 < int(g) < k1}), k1]
    parts: list[_Group] = [_Rows(U, a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]
    if offsets is not None:
        parts.append(_Offsets(offsets[0], offsets[1], k1))
    k = k1 + (0 if offsets is None else offsets[1].shape[0])
    dmin = np.full((T, k), np.inf)
    if not parts:
        return dmin
    c0 = max(parts, key=lambda grp: grp.n).c
    oset = obstacles if isinstance(obstacles, ObstacleSet) else None
    centers = (x0.reshape(-1) + (c0 - q0) @ J.T).reshape(T, m, 3)
    if oset is not None:
        dc = oset._distances(centers)  # (T, m, n_obstacles)
        lip = 1.0
    else:
        dc = obstacles._signed_distance(centers)[..., None]  # (T, m, 1)
        lip = float(getattr(obstacles, "lipschitz", 1.0))
    g0 = (dc - (threshold + SCREEN_SLACK)) / lip
    n_obs = dc.shape[-1]
    moving = (gains > 0)[:, None]
    base = x0 - J3 @ q0  # (m, 3): x0_i - J_i q0
    steps = np.arange(T)[:, None]
    fields = []  # (first row, rows, (pairs, R), entries, their points (T, n, 3)) of every group, for one call
    for grp in parts:
        shift = ((grp.c - c0) @ J.T).reshape(T, m, 3)
        g = g0 - np.sqrt(np.einsum("tmi,tmi->tm", shift, shift))[..., None]
        # r_tij: the smallest e at which pair (i, j) can reach the threshold; a point the
        # actuation does not move (gain 0) is needed by every row or by none
        r = np.divide(g, gains[:, None], out=np.where(g > 0, np.inf, -np.inf), where=moving).reshape(T, -1)
        r_min = r.min(axis=1)
        if np.all(grp.e_box < r_min):  # the whole box is clear
            continue
        e = grp.distances()  # (T, rows of the group)
        flag = e >= r_min[:, None]  # rows the bound cannot clear
        n_rows = np.count_nonzero(flag, axis=1)
        if not n_rows.any():
            continue
        emax = np.where(n_rows > 0, e.max(axis=1), -np.inf)
        pair = _padded_nonzero(r <= emax[:, None])  # (T, pairs): the pairs some flagged row needs
        pts, obj = pair // n_obs, pair % n_obs
        n_pairs = pair.shape[1]
        # few rows: only those (a padded row repeats a real one: the same value, written twice)
        rows = _padded_nonzero(flag) if 2 * int(n_rows.max()) <= grp.n else None
        off = base[pts] if oset is None else base[pts] - _anchors(oset, obj)  # (T, pairs, 3)
        P = grp.points(J3[pts].reshape(T, 3 * n_pairs, nq), off.reshape(T, 3 * n_pairs), rows)
        P = P.reshape(T, n_pairs, 3, -1)  # (T, pairs, 3, rows): the points, minus the anchors
        if oset is not None:
            _write_min(dmin, grp.a, rows, _pair_distances(oset, P, obj).min(axis=1))
            continue
        # a field: only the (pair, row) entries the bound cannot clear (field calls are the
        # expensive part), at most ``take`` per step, padded with a real entry
        R = P.shape[3]
        er = e if rows is None else e[steps, rows]  # (T, R)
        need = r[steps, pair][:, :, None] <= er[:, None, :]  # (T, pairs, R)
        take = _padded_nonzero(need.reshape(T, -1))  # (T, n): flat (pair, row) entries
        fields.append((grp.a, rows, (n_pairs, R), take, P[steps, take // R, :, take % R]))  # (T, n, 3)
    if fields:
        d = obstacles._signed_distance(np.concatenate([f[4] for f in fields], axis=1))
        at = 0
        for a, rows, (n_pairs, R), take, pts_f in fields:
            n = pts_f.shape[1]
            D = np.full((T, n_pairs * R), np.inf)
            D[steps, take] = d[:, at : at + n]  # a padded entry repeats a real one
            _write_min(dmin, a, rows, D.reshape(T, n_pairs, R).min(axis=1))
            at += n
    return dmin


class _Group:
    """Candidates screened together: ``n`` of them from column ``a``, the centre ``c (T, nq)`` of
    their box and ``e_box (T,)``, the largest distance of a candidate from it per step."""

    a: int
    n: int
    c: np.ndarray
    e_box: np.ndarray

    def distances(self) -> np.ndarray:
        """``|U_kt - c_t|`` of every candidate, ``(T, n)``."""
        raise NotImplementedError

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """``Jc (T, 3 pairs, nq)`` times the actuations of the rows ``(T, R)`` (None: all), plus
        ``off (T, 3 pairs)``: ``(T, 3 pairs, rows)``, one product with the offset as one more
        column of Jc."""
        raise NotImplementedError


def _augmented(Jc: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``[Jc, off]``: ``(T, 3 pairs, nq + 1)``."""
    return np.concatenate([Jc, off[..., None]], axis=2)


class _Rows(_Group):
    """Sequences ``U[a:b] (n, T, nq)``."""

    def __init__(self, U: np.ndarray, a: int, b: int) -> None:
        self.U, self.a, self.n = U[a:b], a, b - a
        lo, hi = self.U.min(axis=0), self.U.max(axis=0)  # (T, nq)
        hi -= lo
        self.c = lo + 0.5 * hi
        self.e_box = 0.5 * np.sqrt(np.einsum("ti,ti->t", hi, hi))

    def distances(self) -> np.ndarray:
        D = self.U - self.c
        D *= D
        nq = D.shape[2]
        return np.sqrt(D.reshape(-1, nq) @ np.ones(nq)).reshape(self.n, -1).T

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        T, nq = Jc.shape[0], Jc.shape[2]
        n = self.n if rows is None else rows.shape[1]
        Ut = np.empty((T, nq + 1, n))  # the actuations of the rows and a row of ones
        if rows is None:
            Ut[:, :nq] = self.U.transpose(1, 2, 0)
        else:
            Ut[:, :nq] = self.U[rows, np.arange(T)[:, None]].transpose(0, 2, 1)
        Ut[:, nq] = 1.0
        return np.matmul(_augmented(Jc, off), Ut)


class _Offsets(_Group):
    """Sequences ``center + delta_k`` (``center (T, nq)``, ``delta (n, nq)``: one offset for the
    whole horizon), never formed."""

    def __init__(self, center: np.ndarray, delta: np.ndarray, a: int) -> None:
        self.center, self.delta, self.a, self.n = center, delta, a, delta.shape[0]
        lo, hi = delta.min(axis=0), delta.max(axis=0)
        self.mid = 0.5 * (lo + hi)
        self.c = center + self.mid
        hi -= lo
        self.e_box = np.full(center.shape[0], 0.5 * float(np.sqrt(hi @ hi)))

    def distances(self) -> np.ndarray:
        D = self.delta - self.mid
        e = np.sqrt(np.einsum("ki,ki->k", D, D))
        return np.broadcast_to(e, (self.center.shape[0], self.n))

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        off = off + np.matmul(Jc, self.center[:, :, None])[..., 0]  # the centre's part, (T, 3 pairs)
        nq = Jc.shape[2]
        if rows is None:
            D = np.empty((nq + 1, self.n))  # the offsets and a row of ones, the same at every step
            D[:nq] = self.delta.T
        else:
            D = np.empty((Jc.shape[0], nq + 1, rows.shape[1]))
            D[:, :nq] = self.delta[rows].transpose(0, 2, 1)
        D[..., nq, :] = 1.0
        return np.matmul(_augmented(Jc, off), D)


def _write_min(dmin: np.ndarray, a: int, rows: np.ndarray | None, dr: np.ndarray) -> None:
    """Store a group's smallest distances ``dr (T, rows)`` into ``dmin (T, k)`` from column a
    (``rows (T, R)``: the columns of a gathered group, relative to a; None: every column)."""
    if rows is None:
        dmin[:, a : a + dr.shape[1]] = dr
    else:
        dmin[np.arange(dmin.shape[0])[:, None], a + rows] = dr


def _padded_nonzero(mask: np.ndarray) -> np.ndarray:
    """Column indices of the True entries of each row of ``mask (T, n)`` (some True somewhere),
    ``(T, max count)``; a row with fewer repeats its first index (index 0 for an empty row)."""
    tt, ff = np.nonzero(mask)
    T = mask.shape[0]
    counts = np.bincount(tt, minlength=T)
    starts = np.cumsum(counts) - counts
    out = np.zeros((T, int(counts.max())), dtype=np.intp)
    has = counts > 0
    out[has] = ff[starts[has]][:, None]
    out[tt, np.arange(tt.size) - starts[tt]] = ff
    return out


def _anchors(obs: ObstacleSet, obj: np.ndarray) -> np.ndarray:
    """The point each pair's distance is measured from, ``(T, pairs, 3)``: the sphere's centre,
    or the capsule's end a (spheres first, then capsules, as ``obj (T, pairs)`` counts them)."""
    T = obj.shape[0]
    steps = np.arange(T)[:, None]
    centres = np.broadcast_to(obs.sphere_centers, (T, obs.n_spheres, 3))
    if obs.n_capsules == 0:
        return centres[steps, obj]
    a = np.broadcast_to(obs.capsule_a, (T, obs.n_capsules, 3))
    return np.concatenate([centres, a], axis=1)[steps, obj]


def _pair_distances(obs: ObstacleSet, P: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Signed distances ``(T, pairs, rows)`` to the obstacles ``obj (T, pairs)`` of the set
    (spheres first, then capsules) from ``P (T, pairs, 3, rows)``, each point minus its pair's
    anchor (:func:`_anchors`); ``(T, 1, rows)``, already their minimum over the pairs, for spheres
    of one radius.  P is overwritten."""
    T = P.shape[0]
    steps = np.arange(T)[:, None]
    ks, kc = obs.n_spheres, obs.n_capsules
    if kc == 0:  # spheres: |x - c| - r
        sq = np.einsum("tpir,tpir->tpr", P, P)
        if np.all(obs.sphere_radii == obs.sphere_radii[0]):  # one radius: the root after the minimum
            d = np.sqrt(sq.min(axis=1, keepdims=True))
            d -= obs.sphere_radii[0]
            return d
        np.sqrt(sq, out=sq)
        sq -= obs.sphere_radii[obj][..., None]
        return sq
    # spheres as degenerate capsules (a = b = centre): |x - a - s (b - a)| - r, s clipped to [0, 1]
    AB = np.concatenate([np.zeros((T, ks, 3)), np.broadcast_to(obs._ab, (T, kc, 3))], axis=1)[steps, obj]
    inv = np.concatenate([np.zeros((T, ks)), np.broadcast_to(obs._inv_L2, (T, kc))], axis=1)[steps, obj]
    rad = np.concatenate([obs.sphere_radii, obs.capsule_radii])[obj]  # (T, pairs)
    s = np.einsum("tpir,tpi->tpr", P, AB) * inv[..., None]
    np.clip(s, 0.0, 1.0, out=s)
    P -= AB[..., None] * s[:, :, None, :]
    return np.sqrt(np.einsum("tpir,tpir->tpr", P, P)) - rad[..., None]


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
