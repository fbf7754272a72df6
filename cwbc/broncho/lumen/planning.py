"""Where to steer: a smooth tip path toward an opening (:func:`plan_path`) and the operator's
choice of opening by the route's direction (:func:`select_detection`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicHermiteSpline, make_interp_spline

from ..._checks import check_int, check_range
from .detection import Detection, HasIntrinsics, _as_vector, _intrinsics, _unit
from .geometry import bearing

__all__ = ["plan_path", "select_detection"]


class HasRotation(Protocol):
    """A camera pose: anything with a 3x3 ``rotation`` (world_from_camera), e.g.
    :class:`cwbc.broncho.camera.CameraPose`."""

    @property
    def rotation(self) -> np.ndarray: ...


def _resample_arclength(
    f: Callable[[np.ndarray], np.ndarray],
    t0: float,
    t1: float,
    n: int,
    length: float | None = None,
    extend: np.ndarray | None = None,
    dense: int = 4000,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform in arc length along the curve ``f(t)``, ``t`` in ``[t0, t1]`` (with
    ``length``, the curve is cut at that arc length, or extended straight along ``extend``), and
    the chord lengths ``(dense - 1,)`` of the dense sampling ``f(linspace(t0, t1, dense))`` it
    measured the arc length with."""
    t = np.linspace(t0, t1, dense)
    p = f(t)
    chords = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(chords)])
    total = s[-1] if length is None else length
    want = np.linspace(0.0, total, n)
    out = np.empty((n, 3))
    inside = want <= s[-1]
    tq = np.interp(want[inside], s, t)
    out[inside] = f(tq)
    if np.any(~inside):
        if extend is None:
            raise ValueError("a length beyond the curve's arc length needs the direction to extend along")
        out[~inside] = p[-1] + (want[~inside] - s[-1])[:, None] * extend[None]
    return out, chords


def plan_path(
    start: ArrayLike,
    start_tangent: ArrayLike,
    goal_direction: ArrayLike,
    length: float,
    n: int = 20,
    centerline: ArrayLike | None = None,
) -> np.ndarray:
    """A smooth tip path ``(n, 3)``, points uniform in arc length, total arc length ``length``.

    Without ``centerline``: a cubic Hermite curve (:class:`scipy.interpolate.CubicHermiteSpline`)
    leaving ``start`` along ``start_tangent`` and arriving along ``goal_direction`` at the point
    ``start + c * goal_direction`` on the goal ray, with end tangents of magnitude ``c``; ``c``
    is chosen so that the arc length is ``length`` (the curve's shape is fixed and scales with
    ``c``).  When ``start_tangent`` is parallel to ``goal_direction`` the path is the straight
    segment to ``start + length * goal_direction``; otherwise it ends a bit nearer (the turn
    costs arc length).

    With ``centerline`` ``(k, 3)`` (same frame as ``start``, already in metres -- the camera's
    centreline estimate has an unknown scale and must be rescaled first): an interpolating cubic
    spline (:func:`scipy.interpolate.make_interp_spline`, chord-length parameter, clamped end
    derivatives ``start_tangent`` and ``goal_direction``) through ``start`` and the centreline
    points ahead of it (those with a positive projection on ``start_tangent``), then cut at arc
    length ``length``, or extended straight along ``goal_direction`` when shorter.  Falls back
    to the Hermite path when no centreline point lies ahead.

    ``start_tangent`` and ``goal_direction`` are normalised (any non-zero vectors);
    ``length > 0`` metres; ``n >= 2``.  The path is C1 (continuous tangent) everywhere.
    """
    p0 = _as_vector(start, "start")
    t0 = _unit(_as_vector(start_tangent, "start_tangent", nonzero=True))
    g = _unit(_as_vector(goal_direction, "goal_direction", nonzero=True))
    L = check_range(length, "length", 0.0, lo_open=True)
    n = check_int(n, "n", 2)
    if centerline is not None:
        c = np.asarray(centerline, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 1:
            raise ValueError(f"centerline must have shape (k, 3) with k >= 1, got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("centerline contains NaN or inf")
        ahead = c[(c - p0) @ t0 > 0]
        knots = [p0]
        for q in ahead:
            if np.linalg.norm(q - knots[-1]) > 1e-9 * max(1.0, L):
                knots.append(q)
        if len(knots) >= 2:
            X = np.array(knots)
            tk = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
            spl = make_interp_spline(tk, X, k=3, bc_type=([(1, t0)], [(1, g)]))
            return _resample_arclength(spl, 0.0, tk[-1], n, length=L, extend=g)[0]
    # unit-chord Hermite curve 0 -> g (tangents t0, g); the path is p0 + c * curve, arc length c * unit length
    herm = CubicHermiteSpline([0.0, 1.0], np.stack([np.zeros(3), g]), np.stack([t0, g]))
    unit, chords = _resample_arclength(herm, 0.0, 1.0, n)
    unit_len = float(chords.sum())  # the curve's length over the same 4000 samples
    path: np.ndarray = p0 + (L / unit_len) * unit
    return path


def select_detection(
    detections: Iterable[Detection],
    K: ArrayLike | HasIntrinsics,
    pose_rotation: ArrayLike | HasRotation,
    desired_direction_world: ArrayLike,
    max_angle_deg: float | None = None,
) -> Detection | None:
    """The operator's choice: the detection whose bearing, rotated to the world by
    ``pose_rotation`` (3x3 world_from_camera, or an object with ``.rotation``), is closest in
    angle to ``desired_direction_world`` (3,) (e.g. toward the next branch of the route; any
    non-zero vector).  ``None`` when there is no detection, or when the best is more than
    ``max_angle_deg`` away (if given).  Ties go to the higher score.  Scale-free."""
    dets = list(detections)
    for i, d in enumerate(dets):
        if not isinstance(d, Detection):
            raise ValueError(f"detections[{i}] must be a Detection, got {type(d).__name__}")
    R = pose_rotation.rotation if hasattr(pose_rotation, "rotation") else pose_rotation
    try:
        R = np.asarray(R, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("pose_rotation must be a 3x3 rotation matrix") from None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"pose_rotation must be a finite 3x3 rotation matrix, got shape {R.shape}")
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ValueError("pose_rotation must be a rotation matrix (orthonormal, det +1)")
    want = _unit(_as_vector(desired_direction_world, "desired_direction_world", nonzero=True))
    if max_angle_deg is not None:
        max_angle_deg = check_range(max_angle_deg, "max_angle_deg", 0.0, 180.0)
    k = _intrinsics(K)
    if not dets:
        return None
    angles = [math.degrees(math.acos(float(np.clip(np.dot(R @ bearing(d, k), want), -1.0, 1.0)))) for d in dets]
    best = min(range(len(dets)), key=lambda i: (round(angles[i], 9), -dets[i].score))
    if max_angle_deg is not None and angles[best] > max_angle_deg:
        return None
    return dets[best]
