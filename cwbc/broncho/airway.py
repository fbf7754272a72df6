"""A procedural airway phantom: a bronchial tree from the trachea to subsegmental bronchi.

Anatomy and data sources
------------------------
The tree follows the named anatomy (Jackson & Huber 1943; Boyden 1955 nomenclature):
trachea -> right / left main bronchus -> lobar bronchi (right upper lobe, bronchus
intermedius, right middle and lower lobe; left upper lobe with its upper division and
lingula, left lower lobe) -> the 18 segmental bronchi (right RB1..RB10; left LB1+2, LB3,
LB4, LB5, LB6, LB8 (= the anteromedial basal LB7+8), LB9, LB10) -> two subsegmental
bronchi per segment (``<segment>a``, ``<segment>b``).

Dimensions per generation (:data:`LEVELS`, diameter and length in millimetres, human, adult)
are the ones of Weibel's symmetric "model A" (E. R. Weibel, *Morphometry of the Human
Lung*, Springer 1963, table of airway dimensions at about 3/4 of total lung capacity):
generation 0 (trachea) 18.0 / 120, 1 (main) 12.2 / 47.6, 2 (lobar) 8.3 / 19.0,
3 (segmental) 5.6 / 7.6, 4 (subsegmental) 4.5 / 12.7.  Weibel's model is symmetric; the
asymmetry of the real tree (a short, wide, steep right main bronchus and a long, narrow,
flatter left one; per-branch lengths of the lobar airways) and the branching angles follow
Horsfield & Cumming (*J. Appl. Physiol.* 24:373-383, 1968; *Bull. Math. Biophys.*
29:245-259, 1967: the smaller daughter leaves at the larger angle, typical angles 20-60
degrees; the symmetric model of Horsfield et al. 1971 has 36, 35, 28 and 35 degrees for
generations 1-4, as tabulated by Tu, Inthavong & Ahmadi, *Computational Fluid and Particle
Dynamics in the Human Respiratory System*, Springer 2013, table 3.3) and standard anatomy
(right main bronchus about 25 degrees and left about 45 degrees from the tracheal axis).
:data:`LEVELS` holds the per-generation values; the named branches use their own angles in
:data:`BRANCH_TABLE` and the subsegmental branches the generation-4 angle.  The per-branch
values in :data:`BRANCH_TABLE` are rounded, approximate adult values inside the ranges of
:data:`LEVELS`; they are a plausible phantom, not a patient.  Each level's
``diameter_range_mm`` / ``length_range_mm`` is the accepted range used by the tests
(literature spread plus the randomization).

Randomization
-------------
:func:`make_airway` with ``rng=None`` gives the nominal tree.  With a seed or an explicit
``numpy.random.Generator`` every branch's length, diameter, branching angle and azimuth
are perturbed (uniform factors, :class:`PhantomConfig`), and centrelines get a gentle
random bow; a child's radius never exceeds its parent's (radii never grow distally).

Scale
-----
Human airways are too small for the paper's robot (three 50 mm segments, cable offset
7.5 mm, body diameter 17 mm = ``2 * PlantParams.rod_radius``).  Every length is multiplied
by ``scale`` (default :data:`DEFAULT_SCALE` = 5.0), chosen so that the *narrowest*
segmental bronchus of :data:`BRANCH_TABLE` (5.0 mm) at its distal end (taper 0.95) and
randomized 10 % narrower is still 21.4 mm wide: 2.2 mm per side around the 17 mm body
(:func:`scale_for_robot` gives 4.9 for 2 mm per side; rounded up).  At scale 5 the nominal
segmental bronchi are 25-32 mm wide, lobar 35-52 mm, main bronchi 60-70 mm and the trachea
90 mm (300 mm of it modelled, see ``PhantomConfig.trachea_fraction``).  Subsegmental
bronchi (0.8 x their segment: 20-26 mm) admit the body only with 1.5-4.5 mm per side, so
the 18 targets are placed at the distal end of each segmental bronchus, the entrance of its
subsegmental territory.  :func:`scale_for_robot` computes the factor for another body
diameter and clearance.

Frame (metres, after scaling)
-----------------------------
The robot's base sits at the origin with its body along +z (DESIGN.md).  The trachea
therefore starts at the origin (its entrance) and runs along **+z**: +z is caudal (into the
lung), +x the patient's left, +y anterior (a right-handed frame; superior is -z).  The
figure draws -z upward so the tree looks as in an anterior view.

Lumen and signed distance
-------------------------
Each branch is a centreline polyline ``points (n, 3)`` with radii ``radius (n,)``; between
consecutive points the lumen is a *round cone* (the convex hull of the two end spheres,
a capsule whose radius varies linearly).  The lumen is the union of all round cones.
:meth:`Airway.signed_distance` returns the distance to the lumen **wall**, **positive
inside the lumen**, zero on the wall, negative in the tissue -- the convention an
:class:`~cwbc.control.SDFObstacle` needs for the wall (positive = free space).  It is
``max_i (-sd_i)`` over the round cones' ordinary signed distances ``sd_i`` (negative
inside): exact outside the lumen and a lower bound of the true clearance inside where
cones overlap (never over-estimates clearance).

Shapes: points ``(..., 3)`` -> distances ``(...)``.  Evaluation is vectorized over spatially
sorted chunks of 512 points, each against only the cones that can be nearest (exact, not an
approximation): about 0.2 s for 300 000 points (1000 rollouts x 10 steps x 30 backbone
points) around a route in the full 67-branch tree, about 0.3 s for points spread over the
whole tree (one CPU core); ``branches=`` restricts the lumen for more speed.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from ..io import write_bytes_atomic, write_text_atomic

__all__ = [
    "Level",
    "LEVELS",
    "BRANCH_TABLE",
    "TARGET_NAMES",
    "DEFAULT_SCALE",
    "PhantomConfig",
    "Branch",
    "Target",
    "Airway",
    "GridSDF",
    "make_airway",
    "scale_for_robot",
    "round_cone_sd",
    "load_phantom",
    "save_phantom",
    "plot_airway",
]

#: Default phantom / human length ratio for the paper's robot (17 mm body), see module docstring.
DEFAULT_SCALE = 5.0


@dataclass(frozen=True)
class Level:
    """Dimensions of one airway generation (human, adult; millimetres, degrees)."""

    name: str
    generation: int  # Weibel generation
    diameter_mm: float  # Weibel 1963 model A
    length_mm: float  # Weibel 1963 model A
    branch_angle_deg: float  # Horsfield's symmetric model: angle of a daughter to its parent's axis
    diameter_range_mm: tuple[float, float]  # accepted range (literature spread + randomization)
    length_range_mm: tuple[float, float]


#: Per-generation table: Weibel 1963 model A diameter / length; branching angle of Horsfield's
#: symmetric model (36, 35, 28, 35 degrees for generations 1-4).
LEVELS: dict[str, Level] = {
    lv.name: lv
    for lv in (
        Level("trachea", 0, 18.0, 120.0, 0.0, (15.0, 22.0), (100.0, 140.0)),
        Level("main", 1, 12.2, 47.6, 36.0, (10.0, 16.5), (15.0, 56.0)),
        Level("lobar", 2, 8.3, 19.0, 35.0, (6.0, 11.5), (6.0, 30.0)),
        Level("segmental", 3, 5.6, 7.6, 28.0, (4.5, 7.0), (5.0, 16.0)),
        Level("subsegmental", 4, 4.5, 12.7, 35.0, (3.5, 6.0), (6.0, 16.0)),
    )
}

_L = (-1.0, 0.0, 0.0)  # patient's right (phantom -x)
# name, parent, level, diameter mm, length mm, angle to parent deg, direction hint (x=left, y=anterior, z=caudal)
#: Named branches down to the segmental level (human millimetres, degrees).  The direction of a
#: branch is its parent's end direction turned by ``angle`` toward the part of ``hint`` normal to it.
BRANCH_TABLE: tuple[tuple[str, str | None, str, float, float, float, tuple[float, float, float]], ...] = (
    ("trachea", None, "trachea", 18.0, 120.0, 0.0, (0.0, 0.0, 1.0)),
    # right lung
    ("RMB", "trachea", "main", 14.0, 22.0, 25.0, (-1.0, 0.0, 0.0)),
    ("RUL", "RMB", "lobar", 9.0, 12.0, 80.0, (-1.0, 0.0, -0.7)),
    ("RB1", "RUL", "segmental", 6.0, 10.0, 55.0, (0.0, 0.0, -1.0)),
    ("RB2", "RUL", "segmental", 6.0, 10.0, 55.0, (-0.3, -1.0, -0.3)),
    ("RB3", "RUL", "segmental", 6.0, 10.0, 55.0, (-0.3, 1.0, 0.2)),
    ("BI", "RMB", "lobar", 10.5, 24.0, 12.0, (1.0, 0.0, 0.0)),
    ("RML", "BI", "lobar", 7.0, 14.0, 50.0, (-0.5, 1.0, 0.0)),
    ("RB4", "RML", "segmental", 5.0, 9.0, 35.0, (-1.0, 0.0, 0.0)),
    ("RB5", "RML", "segmental", 5.0, 9.0, 35.0, (1.0, 0.3, 0.3)),
    ("RLL", "BI", "lobar", 9.5, 10.0, 15.0, (0.0, -1.0, 0.0)),
    ("RB6", "RLL", "segmental", 6.5, 9.0, 80.0, (0.0, -1.0, -0.4)),
    ("RBT", "RLL", "lobar", 8.5, 12.0, 10.0, (-0.3, 0.5, 0.0)),
    ("RB7", "RBT", "segmental", 5.0, 9.0, 45.0, (1.0, 0.3, 0.0)),
    ("RB8", "RBT", "segmental", 5.5, 10.0, 40.0, (-0.3, 1.0, 0.0)),
    ("RB9", "RBT", "segmental", 5.5, 10.0, 40.0, (-1.0, 0.0, 0.0)),
    ("RB10", "RBT", "segmental", 6.0, 11.0, 40.0, (0.0, -1.0, 0.0)),
    # left lung
    ("LMB", "trachea", "main", 12.0, 48.0, 45.0, (1.0, 0.0, 0.0)),
    ("LUL", "LMB", "lobar", 10.0, 12.0, 55.0, (0.3, 0.6, -1.0)),
    ("LUD", "LUL", "lobar", 8.0, 9.0, 40.0, (0.0, 0.0, -1.0)),
    ("LB1+2", "LUD", "segmental", 6.0, 10.0, 35.0, (0.2, -1.0, -0.8)),
    ("LB3", "LUD", "segmental", 5.5, 10.0, 50.0, (0.3, 1.0, 0.0)),
    ("LING", "LUL", "lobar", 7.0, 14.0, 55.0, (0.3, 1.0, 1.0)),
    ("LB4", "LING", "segmental", 5.0, 9.0, 35.0, (1.0, 0.0, -0.3)),
    ("LB5", "LING", "segmental", 5.0, 9.0, 35.0, (0.0, 0.3, 1.0)),
    ("LLL", "LMB", "lobar", 9.0, 10.0, 40.0, (-0.2, -0.6, 1.0)),
    ("LB6", "LLL", "segmental", 6.0, 9.0, 80.0, (0.0, -1.0, -0.4)),
    ("LBT", "LLL", "lobar", 8.0, 12.0, 10.0, (0.3, 0.5, 0.0)),
    ("LB8", "LBT", "segmental", 5.5, 10.0, 40.0, (0.0, 1.0, 0.0)),
    ("LB9", "LBT", "segmental", 5.5, 10.0, 40.0, (1.0, 0.0, 0.0)),
    ("LB10", "LBT", "segmental", 6.0, 11.0, 40.0, (0.0, -1.0, 0.0)),
)

#: The 18 target regions (segmental territories): 10 right, 8 left.
TARGET_NAMES: tuple[str, ...] = (
    "RB1", "RB2", "RB3", "RB4", "RB5", "RB6", "RB7", "RB8", "RB9", "RB10",
    "LB1+2", "LB3", "LB4", "LB5", "LB6", "LB8", "LB9", "LB10",
)  # fmt: skip

_JSON_FORMAT = "cwbc-phantom"
_FRAME = "origin = trachea entrance (robot base); +z caudal into the lung, +x patient's left, +y anterior; metres"


def _check_frac(value: Any, name: str, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"PhantomConfig.{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= hi):
        raise ValueError(f"PhantomConfig.{name} must be in [0, {hi}], got {value!r}")
    return v


@dataclass(frozen=True)
class PhantomConfig:
    """How the phantom is built.

    scale : phantom / human length ratio (> 0); default :data:`DEFAULT_SCALE`.
    points_per_branch : centreline points per branch (>= 2; n - 1 round cones per branch).
    length_jitter, diameter_jitter : relative half-widths of the uniform random factors
        (``1 +- jitter``) on branch lengths and diameters, in [0, 0.5].
    angle_jitter_deg, azimuth_jitter_deg : half-widths of the uniform perturbation of the
        branching angle and of its azimuth about the parent's axis (degrees, [0, 45] / [0, 90]).
    bow : largest sideways bow of a centreline as a fraction of its length, [0, 0.2].
    subsegmental : add the two subsegmental bronchi of every segment.
    taper : radius at the distal end of a branch / radius at its start, (0, 1].
    trachea_fraction : the modelled distal part of the trachea, (0, 1]: 0.5 (default) keeps
        the lower 60 mm of the 120 mm human trachea (300 mm at scale 5), as phantoms that
        start below the larynx do, so an insertion need not cross half a metre of straight tube.
    """

    scale: float = DEFAULT_SCALE
    points_per_branch: int = 4
    length_jitter: float = 0.15
    diameter_jitter: float = 0.10
    angle_jitter_deg: float = 8.0
    azimuth_jitter_deg: float = 20.0
    bow: float = 0.05
    subsegmental: bool = True
    taper: float = 0.95
    trachea_fraction: float = 0.5

    def __post_init__(self) -> None:
        tf = _check_frac(self.trachea_fraction, "trachea_fraction", 1.0)
        if tf <= 0:
            raise ValueError(f"PhantomConfig.trachea_fraction must be in (0, 1], got {self.trachea_fraction!r}")
        object.__setattr__(self, "trachea_fraction", tf)
        try:
            s = float(self.scale)
        except (TypeError, ValueError):
            raise ValueError(f"PhantomConfig.scale must be a number > 0, got {self.scale!r}") from None
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"PhantomConfig.scale must be a finite number > 0, got {self.scale!r}")
        object.__setattr__(self, "scale", s)
        if isinstance(self.points_per_branch, bool) or not isinstance(self.points_per_branch, (int, np.integer)):
            raise ValueError(f"PhantomConfig.points_per_branch must be an integer >= 2, got {self.points_per_branch!r}")
        if self.points_per_branch < 2:
            raise ValueError(f"PhantomConfig.points_per_branch must be >= 2, got {self.points_per_branch}")
        object.__setattr__(self, "length_jitter", _check_frac(self.length_jitter, "length_jitter", 0.5))
        object.__setattr__(self, "diameter_jitter", _check_frac(self.diameter_jitter, "diameter_jitter", 0.5))
        object.__setattr__(self, "angle_jitter_deg", _check_frac(self.angle_jitter_deg, "angle_jitter_deg", 45.0))
        object.__setattr__(
            self, "azimuth_jitter_deg", _check_frac(self.azimuth_jitter_deg, "azimuth_jitter_deg", 90.0)
        )
        object.__setattr__(self, "bow", _check_frac(self.bow, "bow", 0.2))
        t = _check_frac(self.taper, "taper", 1.0)
        if t <= 0:
            raise ValueError(f"PhantomConfig.taper must be in (0, 1], got {self.taper!r}")
        object.__setattr__(self, "taper", t)


def scale_for_robot(body_diameter: float, clearance: float = 0.002, segmental_diameter_mm: float | None = None,
                    diameter_jitter: float = 0.10, taper: float = 0.95) -> float:
    """The scale at which the narrowest segmental bronchus, at its tapered distal end and
    narrowed by ``diameter_jitter``, still leaves ``clearance`` (metres, per side) around a
    body of ``body_diameter`` (metres).

    ``scale = (body_diameter + 2 clearance) / ((1 - diameter_jitter) taper d_seg)`` with
    ``d_seg`` the narrowest segmental diameter of :data:`BRANCH_TABLE` (5.0 mm) unless given.
    For the paper's robot (0.017 m, 0.002 m) this is 4.9; :data:`DEFAULT_SCALE` is 5.
    """
    for name, v in (("body_diameter", body_diameter), ("clearance", clearance)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number of metres >= 0, got {v!r}")
    if body_diameter <= 0:
        raise ValueError(f"body_diameter must be > 0 m, got {body_diameter!r}")
    if not 0 <= diameter_jitter < 1:
        raise ValueError(f"diameter_jitter must be in [0, 1), got {diameter_jitter!r}")
    if not 0 < taper <= 1:
        raise ValueError(f"taper must be in (0, 1], got {taper!r}")
    if segmental_diameter_mm is None:
        d_seg = min(row[3] for row in BRANCH_TABLE if row[2] == "segmental")
    else:
        d_seg = float(segmental_diameter_mm)
    if not d_seg > 0:
        raise ValueError(f"segmental_diameter_mm must be > 0, got {segmental_diameter_mm!r}")
    return float((body_diameter + 2 * clearance) / ((1 - diameter_jitter) * taper * d_seg * 1e-3))


# ----------------------------------------------------------------------------- data classes
def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Branch:
    """One airway branch: a centreline ``points (n, 3)`` (metres, proximal first) with lumen
    radii ``radius (n,)`` (metres, > 0); ``parent`` is the name of the branch it leaves
    (``None`` for the trachea)."""

    name: str
    parent: str | None
    points: np.ndarray
    radius: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"branch name must be a non-empty string, got {self.name!r}")
        if self.parent is not None and (not isinstance(self.parent, str) or not self.parent):
            raise ValueError(f"branch {self.name!r}: parent must be a branch name or None, got {self.parent!r}")
        try:
            p = np.array(self.points, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"branch {self.name!r}: points must be numbers with shape (n, 3)") from None
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
            raise ValueError(f"branch {self.name!r}: points must have shape (n, 3) with n >= 2, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"branch {self.name!r}: points contain NaN or inf")
        try:
            r = np.array(self.radius, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"branch {self.name!r}: radius must be numbers with shape (n,)") from None
        if r.shape != (p.shape[0],):
            raise ValueError(
                f"branch {self.name!r}: radius must have shape ({p.shape[0]},) (one per point), got {r.shape}"
            )
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"branch {self.name!r}: radius must be finite and > 0 m, got {r.tolist()}")
        object.__setattr__(self, "points", _frozen(p))
        object.__setattr__(self, "radius", _frozen(r))

    @property
    def length(self) -> float:
        """Centreline length, metres."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from the first to the last centreline point."""
        d = self.points[-1] - self.points[0]
        return d / np.linalg.norm(d)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "parent": self.parent,
            "points": self.points.tolist(),
            "radius": self.radius.tolist(),
        }


@dataclass(frozen=True, eq=False)
class Target:
    """A named target region: ``point (3,)`` (metres) on the centreline of ``branch``."""

    name: str
    branch: str
    point: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"target name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.branch, str) or not self.branch:
            raise ValueError(f"target {self.name!r}: branch must be a branch name, got {self.branch!r}")
        try:
            p = np.array(self.point, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"target {self.name!r}: point must be 3 numbers (metres)") from None
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"target {self.name!r}: point must be 3 finite numbers (metres), got {self.point!r}")
        object.__setattr__(self, "point", _frozen(p))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "branch": self.branch, "point": self.point.tolist()}


# ---------------------------------------------------------------------------- round cones
def _cone_arrays(a: np.ndarray, b: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> dict[str, np.ndarray]:
    """Precompute the shape-only terms of round cones ``(S,)``; degenerate ones (one end
    sphere inside the other, or zero length) become spheres of the larger end."""
    ba = b - a
    l2 = np.einsum("si,si->s", ba, ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    degenerate = a2 <= 1e-12 * np.maximum(l2, 1e-300)
    cone = ~degenerate
    big_is_b = r2 > r1
    sph_c = np.where(big_is_b[:, None], b, a)[degenerate]
    sph_r = np.maximum(r1, r2)[degenerate]
    a, ba, l2, rr, a2, r1, r2 = a[cone], ba[cone], l2[cone], rr[cone], a2[cone], r1[cone], r2[cone]
    lo = np.minimum(a - r1[:, None], a + ba - r2[:, None])
    hi = np.maximum(a + r1[:, None], a + ba + r2[:, None])
    return {
        "lo": _frozen(lo.reshape(-1, 3)),
        "hi": _frozen(hi.reshape(-1, 3)),
        "a": _frozen(a),
        "ba": _frozen(ba),
        "l2": _frozen(l2),
        "il2": _frozen(1.0 / l2),
        "rr": _frozen(rr),
        "a2": _frozen(a2),
        "r1": _frozen(r1),
        "r2": _frozen(r2),
        "aba": _frozen(np.einsum("si,si->s", a, ba)),
        "aa": _frozen(np.einsum("si,si->s", a, a)),
        "k0": _frozen(np.sign(rr) * rr * rr),
        "sph_c": _frozen(sph_c.reshape(-1, 3)),
        "sph_r": _frozen(sph_r),
    }


def _cones_sd(p: np.ndarray, c: Mapping[str, np.ndarray]) -> np.ndarray:
    """Ordinary signed distances (negative inside) of points ``p (N, 3)`` to each round cone,
    ``(N, S)``; exact (I. Quilez's closed form of the round cone, one square root per pair)."""
    pp = np.einsum("ni,ni->n", p, p)[:, None]
    y = p @ c["ba"].T - c["aba"]  # (p - a) . (b - a)
    pa2 = pp - 2.0 * (p @ c["a"].T) + c["aa"]  # |p - a|^2
    l2 = c["l2"]
    x2 = l2 * (l2 * pa2 - y * y)  # |(p - a) l2 - (b - a) y|^2
    np.maximum(x2, 0.0, out=x2)
    z = y - l2
    y2 = y * y * l2
    z2 = z * z * l2
    k = c["k0"] * x2
    a2 = c["a2"]
    il2 = c["il2"]
    near_b = np.sign(z) * a2 * z2 > k  # closest to the end sphere at b
    near_a = ~near_b & (np.sign(y) * a2 * y2 < k)  # closest to the end sphere at a
    side = ~(near_b | near_a)  # closest to the lateral surface
    arg = np.where(near_b, x2 + z2, np.where(near_a, x2 + y2, x2 * (a2 * il2)))
    np.sqrt(arg, out=arg)
    arg += np.where(side, y * c["rr"], 0.0)
    arg *= il2
    arg -= np.where(near_b, c["r2"], c["r1"])
    return arg


def round_cone_sd(points: Any, a: Any, b: Any, r1: float, r2: float) -> np.ndarray:
    """Ordinary signed distance (negative inside, metres) from ``points (..., 3)`` to the round
    cone with end centres ``a``, ``b`` (3,) and end radii ``r1``, ``r2`` (> 0); shape ``(...)``."""
    p = _points(points)
    a = np.asarray(a, dtype=float).reshape(1, 3)
    b = np.asarray(b, dtype=float).reshape(1, 3)
    c = _cone_arrays(a, b, np.array([float(r1)]), np.array([float(r2)]))
    flat = p.reshape(-1, 3)
    return _union_sd(flat, c).reshape(p.shape[:-1])


_CONE_KEYS = ("a", "ba", "l2", "il2", "rr", "a2", "r1", "r2", "aba", "aa", "k0")


def _spread3(v: np.ndarray) -> np.ndarray:
    """Spread the low 10 bits of ``v`` to every third bit (Morton code helper)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x30000FF
    v = (v | (v << 8)) & 0x300F00F
    v = (v | (v << 4)) & 0x30C30C3
    return (v | (v << 2)) & 0x9249249


def _union_sd(flat: np.ndarray, c: Mapping[str, np.ndarray], chunk: int = 512) -> np.ndarray:
    """min over the cones and spheres of ``c`` of the ordinary signed distance, ``(N,)``; exact.

    Points are put in Morton (Z-curve) order and processed in spatially compact chunks; for
    each chunk only the cones whose bounding box is within ``U = min_j sd_j(centre) + chunk
    radius`` of the chunk's box are evaluated (the union's distance is 1-Lipschitz, so no other
    cone can be the minimum).  Every chunk is one vectorized expression."""
    n = flat.shape[0]
    out = np.full(n, np.inf)
    ns = c["l2"].shape[0]
    if ns and n <= chunk:
        out = _cones_sd(flat, c).min(axis=1)
    elif ns:
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        q = ((flat - lo) * (1023.0 / np.maximum(hi - lo, 1e-12))).astype(np.int64)
        order = np.argsort(_spread3(q[:, 0]) | (_spread3(q[:, 1]) << 1) | (_spread3(q[:, 2]) << 2), kind="stable")
        ps = flat[order]
        res = np.empty(n)
        for i in range(0, n, chunk):
            p = ps[i : i + chunk]
            plo, phi = p.min(axis=0), p.max(axis=0)
            ctr = 0.5 * (plo + phi)
            u = _cones_sd(ctr[None], c)[0].min() + 0.5 * float(np.linalg.norm(phi - plo))
            gap = np.maximum(np.maximum(c["lo"] - phi, plo - c["hi"]), 0.0)
            keep = np.einsum("si,si->s", gap, gap) <= u * u if u > 0 else np.all(gap == 0.0, axis=1)
            sub = {k: c[k][keep] for k in _CONE_KEYS}
            res[i : i + chunk] = _cones_sd(p, sub).min(axis=1)
        out[order] = res
    if c["sph_r"].shape[0]:
        d = np.linalg.norm(flat[:, None, :] - c["sph_c"][None], axis=-1) - c["sph_r"]
        out = np.minimum(out, d.min(axis=1))
    return out


def _points(points: Any) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("points must be an array of numbers with shape (..., 3) (metres)") from None
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3) (metres), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or inf")
    return p


class GridSDF:
    """A signed-distance field sampled on a regular grid, evaluated by trilinear interpolation.

    ``origin (3,)`` of node (0, 0, 0), ``spacing`` h (m), ``values (nx, ny, nz)``.  Outside the
    box the value at the nearest box point minus the distance to the box is returned (a lower
    bound of the true value for a 1-Lipschitz field whose region of interest lies in the box:
    conservative for clearance).  Inside, trilinear interpolation of a 1-Lipschitz field errs
    by at most ``sqrt(3) h / 2``; on the smooth lumen wall (the part a clearance test needs) the
    error is second order, ~ ``h^2 / (8 r)`` for a tube of radius r (0.02 mm at h = 1.5 mm,
    r = 12 mm); the ridge on a tube's axis is under-estimated (conservative).
    Callable on points ``(..., 3)`` -> ``(...)``.
    """

    def __init__(self, origin: Any, spacing: float, values: Any) -> None:
        self.origin = np.asarray(origin, dtype=float).reshape(3)
        self.spacing = float(spacing)
        self.values = np.ascontiguousarray(values, dtype=float)
        if self.values.ndim != 3 or min(self.values.shape) < 2:
            raise ValueError(f"values must be a 3-D grid with >= 2 nodes per axis, got shape {self.values.shape}")
        self._flat = self.values.reshape(-1)
        nx, ny, nz = self.values.shape
        self._strides = np.array([ny * nz, nz, 1])
        self._hi = self.origin + self.spacing * (np.array(self.values.shape) - 1)

    def __call__(self, points: Any) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        pc = np.clip(p, self.origin, self._hi)
        outside = np.linalg.norm(p - pc, axis=1)
        g = (pc - self.origin) / self.spacing
        i = np.minimum(g.astype(np.int64), np.array(self.values.shape) - 2)
        f = g - i
        base = i @ self._strides
        sx, sy, sz = self._strides
        v = self._flat
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        c00 = v[base] * (1 - fz) + v[base + sz] * fz
        c01 = v[base + sy] * (1 - fz) + v[base + sy + sz] * fz
        c10 = v[base + sx] * (1 - fz) + v[base + sx + sz] * fz
        c11 = v[base + sx + sy] * (1 - fz) + v[base + sx + sy + sz] * fz
        c0 = c00 * (1 - fy) + c01 * fy
        c1 = c10 * (1 - fy) + c11 * fy
        return (c0 * (1 - fx) + c1 * fx - outside).reshape(shape)


# ------------------------------------------------------------------------------- the tree
@dataclass(frozen=True, eq=False)
class Airway:
    """A bronchial tree: ``branches`` (the first is the root, the trachea), ``targets`` and the
    ``scale`` (phantom / human length ratio) it was built at.  Validated at construction:
    unique names, one root, every parent known, no cycles, every target on a known branch
    and inside the lumen."""

    branches: tuple[Branch, ...]
    targets: tuple[Target, ...] = ()
    scale: float = DEFAULT_SCALE
    _index: dict = field(init=False, repr=False)
    _cones: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        branches = tuple(self.branches)
        targets = tuple(self.targets)
        for i, b in enumerate(branches):
            if not isinstance(b, Branch):
                raise ValueError(f"branches[{i}] must be a Branch, got {type(b).__name__}")
        for i, t in enumerate(targets):
            if not isinstance(t, Target):
                raise ValueError(f"targets[{i}] must be a Target, got {type(t).__name__}")
        if not branches:
            raise ValueError("an airway needs at least one branch (the trachea)")
        try:
            s = float(self.scale)
        except (TypeError, ValueError):
            raise ValueError(f"scale must be a number > 0, got {self.scale!r}") from None
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"scale must be a finite number > 0, got {self.scale!r}")
        index: dict[str, int] = {}
        for i, b in enumerate(branches):
            if b.name in index:
                raise ValueError(f"branch name {b.name!r} appears twice (branches[{index[b.name]}] and [{i}])")
            index[b.name] = i
        roots = [b.name for b in branches if b.parent is None]
        if len(roots) != 1:
            raise ValueError(f"an airway needs exactly one root branch (parent null), got {roots}")
        for b in branches:
            if b.parent is not None and b.parent not in index:
                raise ValueError(f"branch {b.name!r}: parent {b.parent!r} is not a branch of this airway")
        for b in branches:  # cycles
            seen = {b.name}
            cur = b
            while cur.parent is not None:
                if cur.parent in seen:
                    raise ValueError(f"branch {b.name!r}: its parent chain loops back to {cur.parent!r}")
                seen.add(cur.parent)
                cur = branches[index[cur.parent]]
        names: set[str] = set()
        for t in targets:
            if t.name in names:
                raise ValueError(f"target name {t.name!r} appears twice")
            names.add(t.name)
            if t.branch not in index:
                raise ValueError(f"target {t.name!r}: branch {t.branch!r} is not a branch of this airway")
        object.__setattr__(self, "branches", branches)
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "_index", index)
        a = np.concatenate([b.points[:-1] for b in branches])
        bb = np.concatenate([b.points[1:] for b in branches])
        r1 = np.concatenate([b.radius[:-1] for b in branches])
        r2 = np.concatenate([b.radius[1:] for b in branches])
        owner = np.concatenate([np.full(len(b.radius) - 1, i) for i, b in enumerate(branches)])
        object.__setattr__(self, "_cones", {"all": _cone_arrays(a, bb, r1, r2), "raw": (a, bb, r1, r2, owner)})
        if targets:
            d = self.signed_distance(np.stack([t.point for t in targets]))
            bad = [f"{t.name} ({di:.4g} m)" for t, di in zip(targets, d) if not di > 0]
            if bad:
                raise ValueError(f"targets outside the lumen (signed distance to the wall <= 0): {', '.join(bad)}")

    # ------------------------------------------------------------------- queries
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.branches)

    @property
    def root(self) -> Branch:
        return next(b for b in self.branches if b.parent is None)

    def branch(self, name: str) -> Branch:
        """The branch called ``name``."""
        try:
            return self.branches[self._index[name]]
        except KeyError:
            raise ValueError(f"no branch named {name!r}; branches: {', '.join(self.names)}") from None

    def target(self, name: str) -> Target:
        for t in self.targets:
            if t.name == name:
                return t
        raise ValueError(f"no target named {name!r}; targets: {', '.join(t.name for t in self.targets)}")

    def children(self, name: str) -> tuple[Branch, ...]:
        self.branch(name)
        return tuple(b for b in self.branches if b.parent == name)

    def path_to(self, name: str) -> list[str]:
        """Branch names from the root (trachea) to ``name`` (a branch or a target name)."""
        if name not in self._index and any(t.name == name for t in self.targets):
            name = self.target(name).branch
        cur = self.branch(name)
        out = [cur.name]
        while cur.parent is not None:
            cur = self.branch(cur.parent)
            out.append(cur.name)
        return out[::-1]

    def generation(self, name: str) -> int:
        """Number of branchings between the trachea (0) and ``name``."""
        return len(self.path_to(name)) - 1

    def route_centerline(self, target: str) -> np.ndarray:
        """Centreline points ``(n, 3)`` from the trachea entrance to a target's point (metres)."""
        t = self.target(target)
        pts = [self.branch(n).points for n in self.path_to(t.branch)]
        out = [pts[0]] + [p[1:] if np.allclose(p[0], q[-1]) else p for q, p in zip(pts[:-1], pts[1:])]
        line = np.concatenate(out)
        return np.concatenate([line, t.point[None]]) if not np.allclose(line[-1], t.point) else line

    # ----------------------------------------------------------- signed distance
    def _subset(self, branches: Iterable[str] | None) -> Mapping[str, np.ndarray]:
        if branches is None:
            return self._cones["all"]
        names = list(branches)
        if not names:
            raise ValueError("branches must name at least one branch (or be None for all)")
        idx = np.array([self._index[n] if n in self._index else -1 for n in names])
        if np.any(idx < 0):
            unknown = [n for n, i in zip(names, idx) if i < 0]
            raise ValueError(f"unknown branch names {unknown}; branches: {', '.join(self.names)}")
        a, b, r1, r2, owner = self._cones["raw"]
        m = np.isin(owner, idx)
        return _cone_arrays(a[m], b[m], r1[m], r2[m])

    def signed_distance(self, points: Any, branches: Iterable[str] | None = None) -> np.ndarray:
        """Distance to the lumen wall, **positive inside the lumen** (metres), ``(..., 3) -> (...)``.

        ``branches`` restricts the lumen to those branches (the others become tissue: a
        conservative, faster wall for work near one route).
        """
        p = _points(points)
        c = self._subset(branches)
        return -_union_sd(p.reshape(-1, 3), c).reshape(p.shape[:-1])

    def wall_obstacle(self, branches: Iterable[str] | None = None, name: str = "airway wall") -> Any:
        """The lumen wall as a :class:`cwbc.control.SDFObstacle` (positive = inside the lumen =
        free space); ``branches`` as in :meth:`signed_distance` (decided here, once)."""
        from ..control.obstacles import SDFObstacle

        c = self._subset(branches)

        def fn(p: np.ndarray) -> np.ndarray:
            p = np.asarray(p, dtype=float)
            return -_union_sd(p.reshape(-1, 3), c).reshape(p.shape[:-1])

        return SDFObstacle(fn, name=name)

    def sdf_grid(self, branches: Iterable[str] | None = None, spacing: float = 0.0015, margin: float = 0.01) -> "GridSDF":
        """The signed distance of :meth:`signed_distance` (``branches`` as there) sampled on a
        regular grid over the lumen's bounding box plus ``margin``, for fast trilinear lookups
        (:class:`GridSDF`).  Building it evaluates every grid node once (about 1 s for one route
        at the default 1.5 mm)."""
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing must be a finite number > 0 m, got {spacing!r}")
        m = float(margin)
        if not (math.isfinite(m) and m >= 0):
            raise ValueError(f"margin must be a finite number >= 0 m, got {margin!r}")
        names = self.names if branches is None else list(branches)
        sub = [self.branch(n) for n in names]
        lo = np.min([(b.points - b.radius[:, None]).min(0) for b in sub], axis=0) - m
        hi = np.max([(b.points + b.radius[:, None]).max(0) for b in sub], axis=0) + m
        n = np.ceil((hi - lo) / h).astype(int) + 1
        axes = [lo[k] + h * np.arange(n[k]) for k in range(3)]
        P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = self.signed_distance(P, branches=branches).reshape(tuple(n))
        return GridSDF(lo, h, values)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box ``(lo (3,), hi (3,))`` holding the whole lumen (metres)."""
        lo = np.min([(b.points - b.radius[:, None]).min(0) for b in self.branches], axis=0)
        hi = np.max([(b.points + b.radius[:, None]).max(0) for b in self.branches], axis=0)
        return lo, hi

    # ------------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": _JSON_FORMAT,
            "version": 1,
            "frame": _FRAME,
            "scale": self.scale,
            "branches": [b.to_dict() for b in self.branches],
            "targets": [t.to_dict() for t in self.targets],
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "phantom") -> "Airway":
        """Validate and build from the ``phantom.json`` structure; errors name the bad field."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: the top level must be an object with branches, targets, scale")
        missing = [k for k in ("branches", "targets", "scale") if k not in data]
        if missing:
            raise ValueError(f"{source}: missing key(s) {missing} (need branches, targets, scale)")
        known = {"branches", "targets", "scale", "format", "version", "frame", "seed", "config"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; allowed: {sorted(known)}")
        if "format" in data and data["format"] != _JSON_FORMAT:
            raise ValueError(f"{source}: format must be {_JSON_FORMAT!r}, got {data['format']!r}")
        scale = data["scale"]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
            raise ValueError(f"{source}: scale must be a number > 0, got {scale!r}")
        if not isinstance(data["branches"], list):
            raise ValueError(f"{source}: branches must be a list of objects")
        if not isinstance(data["targets"], list):
            raise ValueError(f"{source}: targets must be a list of objects")
        branches = []
        for i, b in enumerate(data["branches"]):
            where = f"{source}: branches[{i}]"
            if not isinstance(b, Mapping):
                raise ValueError(f"{where} must be an object with name, parent, points, radius")
            miss = [k for k in ("name", "parent", "points", "radius") if k not in b]
            if miss:
                raise ValueError(f"{where}: missing key(s) {miss}")
            extra = sorted(set(b) - {"name", "parent", "points", "radius"})
            if extra:
                raise ValueError(f"{where}: unknown key(s) {extra}")
            try:
                branches.append(Branch(b["name"], b["parent"], b["points"], b["radius"]))
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        targets = []
        for i, t in enumerate(data["targets"]):
            where = f"{source}: targets[{i}]"
            if not isinstance(t, Mapping):
                raise ValueError(f"{where} must be an object with name, branch, point")
            miss = [k for k in ("name", "branch", "point") if k not in t]
            if miss:
                raise ValueError(f"{where}: missing key(s) {miss}")
            try:
                targets.append(Target(t["name"], t["branch"], t["point"]))
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        try:
            return cls(tuple(branches), tuple(targets), float(scale))
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``phantom.json`` atomically; returns the path."""
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def save_phantom(airway: Airway, path: str | os.PathLike[str]) -> Path:
    """Write ``airway`` as JSON (atomically)."""
    return airway.save(path)


def load_phantom(path: str | os.PathLike[str]) -> Airway:
    """Read and validate a ``phantom.json``; a bad file raises ValueError naming what is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    return Airway.from_dict(data, source=str(path))


# --------------------------------------------------------------------------- generation
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(axis)
    return v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))


def _perp(d: np.ndarray, hint: np.ndarray) -> np.ndarray:
    h = hint - (hint @ d) * d
    if np.linalg.norm(h) < 1e-6:  # hint along d: any normal
        h = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(h)


def make_airway(rng: int | np.random.Generator | None = None, config: PhantomConfig | None = None) -> Airway:
    """Build the phantom.  ``rng``: ``None`` = the nominal (literature) tree; an int seed or a
    ``numpy.random.Generator`` = a randomized tree (same seed, same tree).  Metres."""
    cfg = PhantomConfig() if config is None else config
    if not isinstance(cfg, PhantomConfig):
        raise ValueError(f"config must be a PhantomConfig, got {type(cfg).__name__}")
    if rng is None:
        gen = None
    elif isinstance(rng, np.random.Generator):
        gen = rng
    elif isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        if rng < 0:
            raise ValueError(f"seed must be an integer >= 0, got {rng}")
        gen = np.random.default_rng(int(rng))
    else:
        raise ValueError(f"rng must be None, an integer seed >= 0 or a numpy Generator, got {rng!r}")

    def u(half: float) -> float:  # uniform in [-half, half]; 0 for the nominal tree
        return 0.0 if gen is None else float(gen.uniform(-half, half))

    s_mm = cfg.scale * 1e-3
    n = cfg.points_per_branch
    tt = np.linspace(0.0, 1.0, n)
    built: dict[str, Branch] = {}
    end_dir: dict[str, np.ndarray] = {}
    order: list[Branch] = []

    def add(name: str, parent: str | None, diam_mm: float, len_mm: float, angle_deg: float, hint: Any) -> None:
        if parent is None:
            start = np.zeros(3)
            d = _unit(np.asarray(hint, dtype=float))
            r_max = np.inf
        else:
            pb = built[parent]
            start = pb.points[-1]
            pd = end_dir[parent]
            h = _perp(pd, np.asarray(hint, dtype=float))
            h = _rotate(h, pd, math.radians(u(cfg.azimuth_jitter_deg)))
            ang = math.radians(max(0.0, angle_deg + u(cfg.angle_jitter_deg)))
            d = _unit(math.cos(ang) * pd + math.sin(ang) * h)
            r_max = float(pb.radius[-1])
        length = len_mm * (1.0 + u(cfg.length_jitter)) * s_mm
        if parent is None:
            length *= cfg.trachea_fraction
        r0 = min(0.5 * diam_mm * (1.0 + u(cfg.diameter_jitter)) * s_mm, r_max)
        radius = r0 * (1.0 - (1.0 - cfg.taper) * tt)
        bow_dir = _perp(d, np.asarray([1.0, 0.3, 0.1]) if gen is None else gen.normal(size=3))
        bow = (0.5 * cfg.bow if gen is None else float(gen.uniform(0.0, cfg.bow))) * length
        if parent is None:
            bow = 0.0  # a straight trachea: the robot's base looks straight down it
        pts = start + np.outer(tt * length, d) + np.outer(4.0 * tt * (1.0 - tt) * bow, bow_dir)
        b = Branch(name, parent, pts, radius)
        built[name] = b
        end_dir[name] = _unit(pts[-1] - pts[-2]) if n > 2 else d
        order.append(b)

    for name, parent, level, diam, length, angle, hint in BRANCH_TABLE:
        add(name, parent, diam, length, angle, hint)
        if level == "segmental" and cfg.subsegmental:
            sub = LEVELS["subsegmental"]
            pd = end_dir[name]
            h = _perp(pd, np.array([0.0, 0.0, -1.0]) if abs(pd[2]) < 0.9 else np.array([1.0, 0.0, 0.0]))
            h = _rotate(h, pd, math.radians(90.0 if gen is None else float(gen.uniform(0.0, 180.0))))
            for suffix, sign in (("a", 1.0), ("b", -1.0)):
                add(name + suffix, name, sub.diameter_mm * diam / LEVELS["segmental"].diameter_mm,
                    sub.length_mm, sub.branch_angle_deg, sign * h)
    targets = tuple(Target(t, t, built[t].points[-1]) for t in TARGET_NAMES)
    return Airway(tuple(order), targets, cfg.scale)


def level_of(name: str) -> str:
    """The anatomical level ("trachea", "main", "lobar", "segmental", "subsegmental") of a
    generated branch name."""
    for n, _p, level, *_ in BRANCH_TABLE:
        if n == name:
            return level
    if name[:-1] in TARGET_NAMES and name[-1] in "ab":
        return "subsegmental"
    raise ValueError(f"{name!r} is not a branch name of the generated phantom")


__all__.append("level_of")


# ------------------------------------------------------------------------------- figure
_LEVEL_COLORS = {
    "trachea": "#c9a3a3",
    "main": "#d8b0b0",
    "lobar": "#e2bfbf",
    "segmental": "#ecd0d0",
    "subsegmental": "#f3e1e1",
}


def draw_tree(ax: Any, airway: Airway, hcoord: int = 0, alpha: float = 1.0, targets: bool = True) -> None:
    """Draw the lumen of every branch on a matplotlib axis, projected on (``hcoord``, -z) in
    millimetres (``hcoord`` 0: anterior view, 1: lateral view; superior up), with the targets."""
    from matplotlib.patches import Circle, Polygon

    for b in airway.branches:
        try:
            level = level_of(b.name)
        except ValueError:
            level = "subsegmental"
        color = _LEVEL_COLORS[level]
        P = np.stack([b.points[:, hcoord], -b.points[:, 2]], axis=1) * 1e3
        R = b.radius * 1e3
        for j in range(len(P) - 1):
            seg = P[j + 1] - P[j]
            L = np.linalg.norm(seg)
            if L > 0:
                nrm = np.array([-seg[1], seg[0]]) / L
                quad = [P[j] + nrm * R[j], P[j + 1] + nrm * R[j + 1], P[j + 1] - nrm * R[j + 1], P[j] - nrm * R[j]]
                ax.add_patch(Polygon(quad, closed=True, fc=color, ec="none", alpha=alpha))
        for j in range(len(P)):
            ax.add_patch(Circle(P[j], R[j], fc=color, ec="none", alpha=alpha))
        ax.plot(P[:, 0], P[:, 1], color="#7a3b3b", lw=0.8, alpha=alpha)
    if targets:
        for t in airway.targets:
            x, y = t.point[hcoord] * 1e3, -t.point[2] * 1e3
            ax.plot(x, y, "o", color="tab:blue", ms=5, zorder=5)
            ax.annotate(t.name, (x, y), xytext=(4, 3), textcoords="offset points", fontsize=8, color="navy", zorder=6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_ylabel("-z (mm, superior up; z runs caudal)")
    ax.grid(alpha=0.3)


#: The two projections of the figures: (title, horizontal coordinate, its label).
VIEWS = (
    ("anterior view", 0, "x (mm, patient's left ->)"),
    ("view from the patient's left", 1, "y (mm, anterior ->)"),
)


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Render a matplotlib Figure to PNG and write it atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = Path(path)
    write_bytes_atomic(path, buf.getvalue())
    return path


def plot_airway(airway: Airway, path: str | os.PathLike[str], title: str | None = None, dpi: int = 110) -> Path:
    """Save a PNG of the tree (anterior and lateral views, superior up) with the labelled
    targets; written atomically.  Returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.5, 1.0]})
    for ax, (vname, hcoord, xlabel) in zip(axes, VIEWS):
        draw_tree(ax, airway, hcoord)
        ax.plot(0, 0, marker="^", color="k", ms=8, zorder=6)
        ax.annotate("robot base", (0, 0), xytext=(6, 4), textcoords="offset points", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_title(vname)
    default = f"airway phantom, {len(airway.branches)} branches, {len(airway.targets)} targets"
    fig.suptitle(title or f"{default}, scale {airway.scale:g}x human")
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def export_phantom(out_dir: str | os.PathLike[str], seed: int | None = None,
                   config: PhantomConfig | None = None) -> dict[str, Path]:
    """Build the phantom for ``seed`` (``None`` = nominal) and write ``out_dir/phantom.json``
    and ``out_dir/phantom.png`` (atomically).  Returns ``{"json": path, "png": path}``."""
    airway = make_airway(seed, config)
    out = Path(out_dir)
    js = airway.save(out / "phantom.json")
    title = (f"airway phantom ({'nominal' if seed is None else f'seed {seed}'}), {len(airway.branches)} branches, "
             f"18 targets, scale {airway.scale:g}x human")
    png = plot_airway(airway, out / "phantom.png", title=title)
    return {"json": js, "png": png}


__all__.append("export_phantom")
