"""The assisted mode's insertion policy and references: how fast to insert per task
(:class:`InsertionPolicy`, :data:`TASK_SETTINGS`), the follow-the-leader shape and tip references
over the MPPI horizon (:func:`follow_the_leader`), and the roadmap's wall seen from the moving
base (:class:`MovingWall`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import bounded, validate_fields
from ...geometry import GridSDF
from ...geometry import SDFObstacle as _SDFObstacle
from ...robot import RobotSpec
from ..insertion import InsertionStage
from ..lumen import plan_path
from .config import NavigationConfig

__all__ = ["InsertionPolicy", "TASK_SETTINGS", "MovingWall", "follow_the_leader", "barrier_lift"]


@dataclass(frozen=True)
class InsertionPolicy:
    """Insertion speed of the assisted mode, per task.

    ``v = v_max * f_clear * f_align`` with ``f_clear = clip(c / slow_clearance, min_fraction, 1)``
    (c the body's clearance from the route wall of the roadmap, m) and ``f_align =
    clip((cos a - cos(turn_angle)) / (1 - cos(turn_angle)), min_fraction, 1)`` (a the angle between
    the tip tangent and the goal direction): slow down near the wall and while the tip turns.
    When the insertion could not move for ``stuck_time`` (the wall blocks it, see
    :func:`~cwbc.broncho.navigation.plant._wall_blocks`, the safety filter holds it back, or the tip does not lead), the stage
    backs off at ``back_off_speed`` for ``back_off_time`` (the shape reference sliding back along
    the body's own path, :func:`_follow_reference`) and the controller tries again from there.
    """

    v_max: float = bounded(0.015, gt=0, unit="m/s")
    slow_clearance: float = bounded(0.002, gt=0, unit="m")
    turn_angle_deg: float = bounded(60.0, gt=0, lt=90, unit="degrees")
    min_fraction: float = bounded(0.4, gt=0, le=1)
    stuck_time: float = bounded(1.0, gt=0, unit="s")
    back_off_time: float = bounded(1.0, gt=0, unit="s")
    back_off_speed: float = bounded(0.01, gt=0, unit="m/s")

    def __post_init__(self) -> None:
        validate_fields(self)

    def speed(self, clearance: float, cos_angle: float) -> float:
        fc = min(1.0, max(self.min_fraction, clearance / self.slow_clearance))
        c0 = math.cos(math.radians(self.turn_angle_deg))
        fa = min(1.0, max(self.min_fraction, (cos_angle - c0) / (1.0 - c0)))
        return self.v_max * fc * fa


#: The assisted tasks: what the task manager does to the MPPI (``clearance_extra`` m added to the
#: barrier and the safety filter's margin, weight multipliers; see cwbc.control.task_manager), the
#: insertion policy, and ``manager``: ModeSettings fields for this robot in the airway.  Advance
#: keeps the balanced weights (the task manager's default x0.02 on the shape term lets the body cut
#: the airway's corners) and advances by speed: the full actuation rate, 20 mm/s insertion, slowing
#: only within 1 mm of the wall and in turns beyond 75 degrees.
TASK_SETTINGS: dict[str, dict[str, Any]] = {
    "balanced": {"modes": (), "insertion": InsertionPolicy()},
    "clearance": {"modes": ("clearance",), "insertion": InsertionPolicy(slow_clearance=0.004), "shield_extra": 0.0005},
    "advance": {
        "modes": ("advance",),
        "insertion": InsertionPolicy(v_max=0.02, slow_clearance=0.001, turn_angle_deg=75.0),
        "manager": {"advance_tip_scale": 1.0, "advance_shape_scale": 1.0, "advance_u_scale": 1.0},
    },
}


def follow_the_leader(
    stage: InsertionStage,
    spec: RobotSpec,
    cfg: NavigationConfig,
    wall: GridSDF,
    x_b: np.ndarray,
    tip: np.ndarray,
    tip_t: np.ndarray,
    goal: np.ndarray,
    v: float,
    body_r: float,
    heading: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The assisted controller's references over the horizon, each in that step's base frame.

    The base moves along the trail over the horizon at insertion speed ``v`` (m/s,
    :meth:`InsertionStage.predict`).  Follow the leader: the desired body lies along "current
    body ``x_b (m, 3)`` (base frame), then the path planned from the tip toward ``goal``", at the
    rest length plus ``tip_lead``, slid forward by the insertion over the horizon
    (:func:`_follow_reference`); the path is long enough for that even when the body is shorter
    than its rest length (a curve cut short would let the body shrink, and the trail would stop
    growing).  The tip reference is the last point, pulled up the roadmap wall's gradient when
    the tip has less than ``centre_clearance`` of room (:func:`_centring`); with ``heading``
    (retrying after a back-off) the distal part of the shape reference points along the goal
    (:func:`_heading_reference`).

    Returns ``(tip_ref (T, 3), shape_ref (T, m, 3), P_t (T, 3), R_t (T, 3, 3))``: the references
    and the predicted base poses."""
    T = cfg.horizon
    s_i = _arc_lengths(x_b)
    steps = (np.arange(1, T + 1) * cfg.dt) * v
    P_t, R_t = stage.predict(steps)
    L_ref = spec.rest_length + cfg.tip_lead
    reach = max(cfg.lookahead, L_ref + max(float(steps.max()), 0.0) - float(s_i[-1]) + 0.005)
    path = plan_path(tip, tip_t, goal, reach, n=max(20, int(math.ceil(20 * reach / cfg.lookahead))))
    s_ref = s_i * (L_ref / s_i[-1])
    shape_w = _follow_reference(stage, x_b, path, s_ref, steps)  # (T, m, 3)
    tip_w = shape_w[:, -1, :]
    tip_w = tip_w + _centring(wall, tip, body_r, cfg.centre_clearance)
    if heading:
        shape_w = _heading_reference(shape_w, tip_w, s_ref, goal, cfg.heading_length)
    shape_ref = np.einsum("tmj,tjk->tmk", shape_w - P_t[:, None, :], R_t)  # each step's base frame
    tip_ref = np.einsum("tj,tjk->tk", tip_w - P_t, R_t)
    return tip_ref, shape_ref, P_t, R_t


def barrier_lift(room: float, zone: float, floor: float, slack: float) -> float:
    """How far (m) to raise the roadmap's wall for the MPPI's barrier so that its clearance
    follows the body: the barrier keeps ``zone`` of room (m), the body has ``room`` now (its
    smallest clearance on the roadmap, m); the barrier's clearance becomes ``min(zone, max(floor,
    room - slack))``: unchanged while the body has ``zone + slack`` or more, else the room the
    body has less ``slack`` (what a step may give up), never below ``floor`` (the safety filter's
    margin: below it every sample is barred again and the least violating wins, as the filter's
    repair asks).  Returns ``zone`` minus that clearance (>= 0), the lift of
    :meth:`~cwbc.geometry.GridSDF.raised`."""
    keep = min(zone, max(floor, room - slack))
    return max(0.0, zone - keep)


def _curve_at(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = np.clip(s, 0.0, S[-1])
    return np.stack([np.interp(s, S, points[:, k]) for k in range(3)], axis=-1)


def _heading_reference(
    shape_w: np.ndarray, tip_w: np.ndarray, s_ref: np.ndarray, goal: np.ndarray, length: float
) -> np.ndarray:
    """The shape reference with its distal part turned toward the goal direction.

    shape_w (T, m, 3) the reference points of each horizon step (world), tip_w (T, 3) the tip
    references, s_ref (m,) the points' arc lengths along the reference, goal (3,) a unit direction.
    A point ``ds = s_ref[-1] - s_ref[i]`` behind the tip is moved toward the straight line through
    the tip reference along ``goal`` (the point ``tip_w - ds goal``), with weight
    ``1 - ds / length`` (0 beyond ``length``): the reference ends at the tip reference, pointing
    along ``goal``.  ``length`` 0 returns ``shape_w`` unchanged.  Returns (T, m, 3)."""
    if length <= 0:
        return shape_w
    ds = s_ref[-1] - s_ref  # (m,)
    w = np.clip(1.0 - ds / length, 0.0, 1.0)[None, :, None]
    line = tip_w[:, None, :] - ds[None, :, None] * np.asarray(goal, dtype=float)[None, None, :]
    bent: np.ndarray = (1.0 - w) * shape_w + w * line
    return bent


def _follow_reference(
    stage: InsertionStage, x_b: np.ndarray, path: np.ndarray, s_ref: np.ndarray, steps: np.ndarray
) -> np.ndarray:
    """The follow-the-leader shape reference of each horizon step, world ``(T, m, 3)``.

    The curve "trail behind the base, base, current body (``x_b (m, 3)``, base frame), planned
    ``path (n, 3)`` from the tip" is sampled at the arc lengths ``s_ref (m,)`` (from the base)
    slid by each step's insertion ``steps (T,)`` (m): forward, the body moves on into the path;
    backing off (negative steps), it slides back along its own path onto the trail it came
    along, so that a retreat asks for no new shape.  (A reference that stayed where the body is
    while the base pulls back would press the body toward the wall it is stuck at, and the
    safety filter would refuse every retreat.)"""
    tail = stage.trail_behind(0.005 - float(steps.min())) if float(steps.min()) < 0 else np.zeros((0, 3))
    curve = np.concatenate([tail, stage.p[None], stage.to_world(x_b), path[1:]])
    behind = float(np.linalg.norm(np.diff(curve[: len(tail) + 1], axis=0), axis=1).sum())
    return _curve_at(curve, behind + s_ref[None, :] + np.maximum(steps, -behind)[:, None])


def _arc_lengths(x: np.ndarray) -> np.ndarray:
    """Arc length from the base (origin of the base frame) to each backbone point (m,)."""
    pts = np.concatenate([np.zeros((1, 3)), x])
    return np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))


def _grad(fn: Callable[[np.ndarray], ArrayLike], p: np.ndarray, h: float = 5e-4) -> np.ndarray:
    """Unit gradient of a scalar field at ``p`` (central differences; zero vector if flat)."""
    P = p + h * np.concatenate([np.eye(3), -np.eye(3)])
    v = np.asarray(fn(P), dtype=float)
    g = (v[:3] - v[3:]) / (2 * h)
    n = float(np.linalg.norm(g))
    return g / n if n > 1e-12 else np.zeros(3)


def _centring(wall: GridSDF, p: np.ndarray, body_r: float, room: float) -> np.ndarray:
    """The offset (3,) that gives a point with less than ``room`` of body clearance from the
    roadmap's wall ``wall`` that much room, to first order: up the wall distance's gradient by
    the missing room (zero when the point has the room)."""
    c = float(wall(p)) - body_r
    if c >= room:
        return np.zeros(3)
    return (room - c) * _grad(wall, p)


def _wall_at(wall: Callable[[np.ndarray], np.ndarray], x: np.ndarray, P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The wall distance at points ``x (T, n, 3)`` given in the frames ``(P (T, 3), R (T, 3,
    3))``, i.e. at ``P[t] + R[t] @ x[t, i]``: ``(T, n)``.  The placed points are formed
    coordinate-major, ``(3, T, n)`` (2-5x faster than into ``(T, n, 3)``, and bit for bit the
    same sums), which a :class:`~cwbc.geometry.GridSDF` looks up as they are
    (:meth:`~cwbc.geometry.GridSDF.at_columns`); another field gets them point-major."""
    w = np.einsum("tnj,tij->itn", x, R)
    w += P.T[:, :, None]
    if isinstance(wall, GridSDF):
        return wall.at_columns(w)
    return np.asarray(wall(np.ascontiguousarray(w.transpose(1, 2, 0)))).reshape(x.shape[:2])


class MovingWall(_SDFObstacle):
    """The roadmap's wall seen from the robot's base at each step of the MPPI horizon.

    MPPI predicts the backbone in the base frame; the base moves along the trail over the
    horizon, so the points of step t are placed in the world with that step's base pose
    ``(P[t], R[t])`` before the wall distance is looked up.  ``batch_shape = (T,)`` like a
    moving obstacle set: the linear-rollout cost hands over points with the horizon as the
    leading axis, ``(T, ..., 3)``; any other shape is placed with the first pose.
    """

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], P: np.ndarray, R: np.ndarray) -> None:
        super().__init__(fn, name="airway wall (route roadmap, moving base frame)")
        self.P, self.R = P, R
        self.batch_shape = (P.shape[0],)
        # the poses, for costs that place the points themselves (SDFObstacle.frames): the
        # distance at x in step t is fn(P[t] + R[t] x)
        self.frames = (P, R)

    def _signed_distance(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        T = self.P.shape[0]
        if p.ndim >= 2 and p.shape[0] == T:
            return _wall_at(self.fn, p.reshape(T, -1, 3), self.P, self.R).reshape(p.shape[:-1])
        w = self.P[0] + p.reshape(-1, 3) @ self.R[0].T
        return np.asarray(self.fn(w)).reshape(p.shape[:-1])
