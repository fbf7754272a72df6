"""The robot in the airway: an insertion stage carrying the active segments, and wall contacts.

Follow-the-leader insertion
---------------------------
A bronchoscopic robot is a long passive shaft pushed by an insertion stage, with the robot
description's active segments at its distal end.  The shaft follows the path its tip has
travelled (the leader): :class:`Trail` records the tip positions (world frame, the phantom's
frame, metres) as an arc-length parametrized polyline, and :class:`InsertionStage` places the
base of the active segments on that trail at arc length ``s_base``; advancing the stage by
``v dt`` moves the base ``v dt`` further along the trail.  The base frame's z axis is the
trail's tangent at ``s_base`` (a central chord over ``tangent_window``), its x/y axes are
carried from step to step by parallel transport (the minimal rotation taking the previous
tangent to the new one), so the frame does not twist.  Initially the robot is straight, its
base at the trachea entrance (the origin) looking along +z (DESIGN.md's base frame), and the
trail is the straight line from the base to the tip.

The active segments' backbone in the world is ``p_base + R_base @ x`` with ``x (m, 3)`` the
backbone in the base frame (:func:`cwbc.model.backbone`).  The base never overtakes its own
tip: ``s_base`` stays at least ``min_lead`` (default half the robot's rest length) behind the
trail's end, and it never retracts behind the entrance (``s_base >= 0``).

Wall contact
------------
The body is a tube of radius ``body_radius`` (``spec.plant.rod_radius``, 8.5 mm) around the
backbone.  Its clearance is ``airway.signed_distance(point) - body_radius``, the distance from
the body surface to the wall (negative: the body cuts into the wall), evaluated on a dense
sampling of the active segments (``points_per_segment`` = 20 per segment, 2.5 mm apart on the
default robot) including the tip, against the **whole** tree.  A *wall contact* is a rising
edge of "the smallest clearance is below zero" (the issue's definition); a contact ends when the
clearance is back above ``release`` (default 0.5 mm, a hysteresis so that a body grazing the
wall at +-0.01 mm is one contact, not a hundred).  The passive shaft is not counted (it lies on
the path the tip has already travelled).

A *contact episode* (:class:`ContactEpisodes`) counts the same touches in time instead: it starts
when the smallest clearance goes below zero and ends once the body has been clear (clearance
>= 0) for ``episode_gap`` seconds (default 1 s).  The 0.5 mm hysteresis is small against a
body that chatters along the wall (in a 30 s joystick trial 90 % of the re-contacts came within
0.5 s of the last, median gap 0.10 s), so the rising-edge count counts chatter; the episode's
time gap does the debouncing, and "clear" is simply "not touching" (clearance >= 0, not above
``release``): one threshold defines touching, and a body resting a fraction of a millimetre off
the wall for a second has left it.  The penetration depth (``max_penetration``, the deepest
the body went into the wall) is measured beside the smallest clearance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike

from .._checks import check_number
from ..model import backbone as model_backbone
from ..robot import RobotSpec
from .airway import Airway

__all__ = [
    "Trail",
    "InsertionStage",
    "ContactMonitor",
    "ContactEpisodes",
    "contact_episodes",
    "transport_frame",
    "transport_frames",
    "frame_from_tangent",
]


def _vec3(value: ArrayLike, name: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (metres), got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers (metres), got {value!r}")
    return v


def frame_from_tangent(t: ArrayLike, hint: ArrayLike = (1.0, 0.0, 0.0)) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit tangent ``t`` and whose first column is
    ``hint`` made orthogonal to it."""
    z = _vec3(t, "tangent")
    n = float(np.linalg.norm(z))
    if n < 1e-12:
        raise ValueError("tangent must be a non-zero vector")
    z = z / n
    x = np.asarray(hint, dtype=float) - z * float(np.dot(hint, z))
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z * z[1]
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def transport_frame(R: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    """Parallel transport of the frame ``R`` (z = its tangent) to the unit tangent ``t_new``:
    the minimal rotation taking ``R[:, 2]`` to ``t_new``, applied to the whole frame."""
    return transport_frames(R, np.asarray(t_new, dtype=float)[None])[0]


def transport_frames(R: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """:func:`transport_frame` of ``R`` to each of ``tangents (k, 3)``: ``(k, 3, 3)``.  The
    rotations' products and SVDs are stacked (numpy's stacked products and SVDs give each
    matrix what it gets alone, bit for bit), one call each instead of one per frame."""
    a = R[:, 2]
    a0, a1, a2 = a.tolist()
    out = np.empty((len(tangents), 3, 3))
    turn, Ks, ss, cs = [], [], [], []
    for i, t_new in enumerate(tangents):
        b = t_new / np.linalg.norm(t_new)
        b0, b1, b2 = b.tolist()
        v = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])  # np.cross(a, b), its arithmetic
        c = float(np.dot(a, b))
        s = float(np.linalg.norm(v))
        if s < 1e-12:
            # aligned: the frame itself; reversed (never happens on a trail): rebuilt
            out[i] = R if c > 0 else frame_from_tangent(b, R[:, 0])
            continue
        k = v / s
        Ks.append([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        turn.append(i)
        ss.append(s)
        cs.append(c)
    if turn:
        Kx = np.array(Ks)
        s_, c_ = np.array(ss)[:, None, None], np.array(cs)[:, None, None]
        Rot = np.eye(3) + s_ * Kx + (1.0 - c_) * (Kx @ Kx)
        # re-orthonormalize (round-off over thousands of steps)
        u, _, vt = np.linalg.svd(Rot @ R)
        out[turn] = u @ vt
    return out


class Trail:
    """The path travelled by the tip: a polyline (world frame, metres) with arc length.

    ``points (n >= 2, 3)`` start it; :meth:`extend` appends a tip position when it is at least
    ``spacing`` from the last point and ahead of the trail's end (within ``max_turn_deg``).  :meth:`at` interpolates positions at arc lengths
    (clamped to ``[0, length]``).
    """

    def __init__(
        self, points: ArrayLike, spacing: float = 1e-3, max_turn_deg: float = 45.0, end_window: float = 0.005
    ) -> None:
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
            raise ValueError(f"trail points must be a finite (n >= 2, 3) array, got shape {p.shape}")
        self.spacing = check_number(spacing, "spacing", strict=True)
        self.max_turn_deg = check_number(max_turn_deg, "max_turn_deg", strict=True)
        self.end_window = check_number(end_window, "end_window", strict=True)
        self._p = [row.copy() for row in p]
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        if np.any(seg <= 0):
            raise ValueError("trail points must be distinct consecutive points")
        self._s = list(np.concatenate([[0.0], np.cumsum(seg)]))
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def length(self) -> float:
        return float(self._s[-1])

    @property
    def points(self) -> np.ndarray:
        return self._arrays()[0]

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            self._cache = (np.array(self._p), np.array(self._s))
        return self._cache

    def extend(self, point: ArrayLike, heading: ArrayLike | None = None) -> bool:
        """Append ``point`` if it is at least ``spacing`` from the last point and *ahead*: the
        step makes less than ``max_turn_deg`` with ``heading`` (the leader's own direction, e.g.
        the tip tangent; default: the direction the trail ends in, over its last ``end_window``
        m).  A tip that swings sideways or pulls back does not draw the path the shaft will
        follow (a zig-zag trail would swing the base).  Returns whether it was appended."""
        p = _vec3(point, "trail point")
        step = p - self._p[-1]
        d = float(np.linalg.norm(step))
        if d < self.spacing:
            return False
        if heading is None:
            h = self.tangent(self.length, 0.5 * self.end_window)
        else:
            h = _vec3(heading, "heading")
            h = h / max(float(np.linalg.norm(h)), 1e-300)
        if float(step @ h) < math.cos(math.radians(self.max_turn_deg)) * d:
            return False
        self._p.append(p.copy())
        self._s.append(self._s[-1] + d)
        self._cache = None
        return True

    def truncate(self, length: float) -> None:
        """Forget the trail beyond arc length ``length`` (m; at least one ``spacing`` is kept): the
        path ahead of a leader that has pulled back is no longer where the body goes."""
        L = max(check_number(length, "length"), self.spacing)
        if L >= self.length:
            return
        P, S = self._arrays()
        k = int(np.searchsorted(S, L, side="right"))  # points 0..k-1 lie within L
        end = self.at(L)
        keep_p, keep_s = [row.copy() for row in P[:k]], list(S[:k])
        if L - keep_s[-1] > 1e-9:
            keep_p.append(end)
            keep_s.append(L)
        self._p, self._s = keep_p, keep_s
        self._cache = None

    def at(self, s: ArrayLike) -> np.ndarray:
        """Points at arc lengths ``s (...)`` -> ``(..., 3)`` (clamped to the trail)."""
        P, S = self._arrays()
        s = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), S[-1])  # np.clip, without its overhead
        i = np.clip(np.searchsorted(S, s, side="right") - 1, 0, len(S) - 2)
        w = ((s - S[i]) / (S[i + 1] - S[i]))[..., None]
        points: np.ndarray = P[i] * (1.0 - w) + P[i + 1] * w
        return points

    def tangent(self, s: float, window: float) -> np.ndarray:
        """Unit chord direction from ``s - window`` to ``s + window`` (clamped to the trail)."""
        lo, hi = max(0.0, s - window), min(self.length, s + window)
        if hi - lo < 1e-9:
            lo, hi = max(0.0, hi - 2 * window), hi
        ends = self.at(np.array([hi, lo]))
        d = ends[0] - ends[1]
        n = float(np.linalg.norm(d))
        if n < 1e-12:
            P = self.points
            d, n = P[-1] - P[0], float(np.linalg.norm(P[-1] - P[0]))
        unit: np.ndarray = d / n
        return unit


@dataclass(init=False)
class InsertionStage:
    """An insertion stage pushing the active segments along the trail of their tip.

    spec : the robot (its segments are the active segments).
    tangent_window : half-width of the chord giving the base tangent, m (default 10 mm).
    min_lead : the base stays at least this far (arc length) behind the trail's end, m
        (default ``None`` = half the robot's rest length).
    start : base position at ``s_base = 0`` (default the origin, the trachea entrance), and
        the robot's initial direction ``direction`` (default +z); any 3 numbers, stored as
        float arrays (``direction`` normalized).
    """

    spec: RobotSpec
    tangent_window: float
    min_lead: float
    start: np.ndarray
    direction: np.ndarray
    s_base: float

    def __init__(
        self,
        spec: RobotSpec,
        tangent_window: float = 0.01,
        min_lead: float | None = None,
        start: ArrayLike = (0.0, 0.0, 0.0),
        direction: ArrayLike = (0.0, 0.0, 1.0),
    ) -> None:
        if not isinstance(spec, RobotSpec):
            raise ValueError(f"spec must be a RobotSpec, got {type(spec).__name__}")
        self.spec = spec
        self.tangent_window = check_number(tangent_window, "tangent_window", strict=True)
        lead = 0.5 * spec.rest_length if min_lead is None else min_lead
        self.min_lead = check_number(lead, "min_lead")
        self.start = _vec3(start, "start")
        d = _vec3(direction, "direction")
        if np.linalg.norm(d) < 1e-12:
            raise ValueError("direction must be a non-zero vector")
        self.direction = d / np.linalg.norm(d)
        self.s_base = 0.0
        self.reset()

    def reset(self, q0: ArrayLike | None = None) -> None:
        """Base at the start, robot straight along ``direction`` (q0 only sets the trail length)."""
        q0 = self.spec.zero() if q0 is None else self.spec.check(q0, "q0")
        L = float(self.spec.lengths(q0).sum())
        n = max(2, int(math.ceil(L / 1e-3)) + 1)
        self.trail = Trail(self.start + np.linspace(0.0, L, n)[:, None] * self.direction)
        self.s_base = 0.0
        self.R = frame_from_tangent(self.direction)
        self.p = self.start.copy()
        self.inserted = 0.0  # total stage travel (m), forward and back

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base position (3,) and rotation (3, 3) (world_from_base)."""
        return self.p.copy(), self.R.copy()

    def _s_max(self) -> float:
        """The farthest the base may go along the trail: ``min_lead`` behind its end (m)."""
        return max(0.0, self.trail.length - self.min_lead)

    def lead_room(self) -> float:
        """How far (m) the base can still advance before it comes ``min_lead`` behind the trail's
        end (0 when the tip has not drawn the trail far enough ahead: the tip does not lead)."""
        return max(0.0, self._s_max() - self.s_base)

    def advance(self, distance: float) -> float:
        """Move the base by ``distance`` m along the trail (negative retracts), clamped to
        ``[0, trail length - min_lead]``; returns the distance actually moved."""
        d = float(distance)
        if not math.isfinite(d):
            raise ValueError(f"insertion distance must be finite, got {distance!r}")
        s_max = self._s_max()
        if d >= 0:  # forward, never past s_max (and never backward because of it)
            s_new = max(self.s_base, min(self.s_base + d, s_max))
        else:
            s_new = max(0.0, self.s_base + d)
        moved = s_new - self.s_base
        self.s_base = s_new
        self.p = self.trail.at(s_new)
        self.R = transport_frame(self.R, self.trail.tangent(s_new, self.tangent_window))
        self.inserted += abs(moved)
        return moved

    def predict(self, distances: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Base poses after advancing by each of ``distances (T,)`` (m, from the current pose;
        clamped like :meth:`advance`), without moving: positions (T, 3), rotations (T, 3, 3)."""
        d = np.asarray(distances, dtype=float).reshape(-1)
        s_max = self._s_max()
        s = np.where(
            d >= 0, np.maximum(self.s_base, np.minimum(self.s_base + d, s_max)), np.maximum(0.0, self.s_base + d)
        )
        P = self.trail.at(s)
        # one frame per distinct arc length (the safety filter asks for the same advance many
        # times); each is computed as for that value alone
        su, inv = np.unique(s, return_inverse=True)
        Ru = transport_frames(self.R, np.array([self.trail.tangent(float(si), self.tangent_window) for si in su]))
        return P, Ru[inv.reshape(-1)]

    def trail_behind(self, length: float, spacing: float = 0.002) -> np.ndarray:
        """The trail the base has come along: points from ``length`` m (at most ``s_base``)
        behind the base up to, not including, the base, about ``spacing`` m apart, ``(n, 3)``
        (n = 0 with the base at the entrance).  Backing off, the body slides back onto it."""
        back = min(check_number(length, "length"), self.s_base)
        if back < 1e-6:
            return np.zeros((0, 3))
        n = max(1, int(math.ceil(back / check_number(spacing, "spacing", strict=True))))
        return self.trail.at(np.linspace(self.s_base - back, self.s_base, n + 1)[:-1])

    def to_world(self, x_base: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in the base frame -> world."""
        x_world: np.ndarray = self.p + np.asarray(x_base, dtype=float) @ self.R.T
        return x_world

    def to_base(self, x_world: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in the world -> base frame."""
        x_base: np.ndarray = (np.asarray(x_world, dtype=float) - self.p) @ self.R
        return x_base

    @overload
    def backbone_world(
        self, q: ArrayLike, points_per_segment: int = ..., frames: Literal[False] = ...
    ) -> np.ndarray: ...

    @overload
    def backbone_world(
        self, q: ArrayLike, points_per_segment: int = ..., *, frames: Literal[True]
    ) -> tuple[np.ndarray, np.ndarray]: ...

    @overload
    def backbone_world(
        self, q: ArrayLike, points_per_segment: int = ..., frames: bool = ...
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...

    def backbone_world(
        self, q: ArrayLike, points_per_segment: int = 10, frames: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The active segments' backbone at ``q`` in the world, ``(m, 3)`` (and rotations
        ``(m, 3, 3)`` world_from_point when ``frames``)."""
        if frames:
            x, R = model_backbone(self.spec, q, points_per_segment, frames=True)
            return self.to_world(x), np.einsum("ij,mjk->mik", self.R, R)
        return self.to_world(model_backbone(self.spec, q, points_per_segment))

    def record_tip(self, tip_world: ArrayLike, tip_tangent: ArrayLike | None = None) -> None:
        """The leader: extend the trail with the tip position when the tip moved ahead along its
        own tangent (``tip_tangent``, world; default: along the trail's end)."""
        self.trail.extend(tip_world, tip_tangent)


@dataclass
class ContactEpisodes:
    """Contact episodes in time (see the module docstring): an episode starts at a sample whose
    smallest clearance is below zero while none is open, and ends at the first sample by which
    the body has been clear (clearance >= 0) for ``gap`` seconds, counted from the first clear
    sample (a sample holds until the next one: touches at 1.0 s and 2.2 s with clear samples
    from 1.2 s on are two episodes at a 1 s gap, at 2.15 s one).  Feed samples in time order
    with :meth:`update`.

    gap : s (>= 0; 0: every touch after a clear sample is a new episode) [1.0].
    """

    gap: float = 1.0
    count: int = field(init=False, default=0)
    active: bool = field(init=False, default=False)
    starts: list[float] = field(init=False, default_factory=list)
    _clear_since: float | None = field(init=False, default=None, repr=False)
    _t_last: float = field(init=False, default=-math.inf, repr=False)

    def __post_init__(self) -> None:
        self.gap = check_number(self.gap, "episode_gap")

    def reset(self) -> None:
        self.count, self.active, self.starts = 0, False, []
        self._clear_since, self._t_last = None, -math.inf

    def update(self, t: float, clearance: float) -> bool:
        """One sample: time ``t`` (s, not before the previous sample) and the body's smallest
        clearance (m).  Returns whether an episode is open after it."""
        t = float(t)
        if not math.isfinite(t) or t < self._t_last:
            raise ValueError(f"contact samples must come in time order (finite t), got t = {t} after {self._t_last}")
        self._t_last = t
        # a sample holds until the next: by ``t`` the body has been clear since ``_clear_since``
        # (1e-12: sample times are sums of dt)
        if self.active and self._clear_since is not None and t - self._clear_since >= self.gap - 1e-12:
            self.active, self._clear_since = False, None
        if clearance < 0.0:
            if not self.active:
                self.active = True
                self.count += 1
                self.starts.append(t)
            self._clear_since = None
        elif self.active and self._clear_since is None:
            self._clear_since = t
        return self.active


def contact_episodes(t: ArrayLike, clearance: ArrayLike, gap: float = 1.0) -> int:
    """The number of contact episodes (:class:`ContactEpisodes`) in a series of sample times
    ``t (n,)`` (s, non-decreasing) and smallest clearances ``clearance (n,)`` (m)."""
    ts, cs = np.asarray(t, dtype=float).reshape(-1), np.asarray(clearance, dtype=float).reshape(-1)
    if ts.shape != cs.shape:
        raise ValueError(f"t and clearance must have the same length, got {ts.size} and {cs.size}")
    ep = ContactEpisodes(gap)
    for ti, ci in zip(ts, cs):
        ep.update(float(ti), float(ci))
    return ep.count


@dataclass
class ContactMonitor:
    """Counts wall contacts (rising edges, see the module docstring), contact episodes
    (:class:`ContactEpisodes`), the smallest clearance from the body surface to the wall and the
    deepest penetration into it.

    airway : the phantom (its whole tree is the wall); body_radius : m (> 0);
    release : clearance above which a contact ends, m (>= 0, default 0.5 mm);
    episode_gap : how long the body must be clear for a contact episode to end, s (>= 0, 1 s).
    """

    airway: Airway
    body_radius: float
    release: float = 5e-4
    episode_gap: float = 1.0
    contacts: int = field(init=False, default=0)
    in_contact: bool = field(init=False, default=False)
    min_clearance: float = field(init=False, default=math.inf)
    episodes: ContactEpisodes = field(init=False)

    def __post_init__(self) -> None:
        self.body_radius = check_number(self.body_radius, "body_radius", strict=True)
        self.release = check_number(self.release, "release")
        self.episodes = ContactEpisodes(self.episode_gap)
        self.episode_gap = self.episodes.gap

    def reset(self) -> None:
        self.contacts = 0
        self.in_contact = False
        self.min_clearance = math.inf
        self.episodes.reset()

    @property
    def max_penetration(self) -> float:
        """The deepest the body has gone into the wall, m (>= 0; 0 when it never touched)."""
        return max(0.0, -self.min_clearance)

    def clearance(self, points_world: np.ndarray) -> np.ndarray:
        """Clearance of the body surface at each backbone point ``(..., 3)`` -> ``(...)``, m."""
        c: np.ndarray = self.airway.signed_distance(points_world) - self.body_radius
        return c

    def update(self, points_world: np.ndarray, t: float | None = None) -> float:
        """Check one backbone ``(m, 3)`` (world) at time ``t`` (s; the contact episodes are
        counted only for samples that give it); returns its smallest clearance (m)."""
        c = float(self.clearance(points_world).min())
        self.min_clearance = min(self.min_clearance, c)
        if not self.in_contact and c < 0.0:
            self.in_contact = True
            self.contacts += 1
        elif self.in_contact and c > self.release:
            self.in_contact = False
        if t is not None:
            self.episodes.update(t, c)
        return c
