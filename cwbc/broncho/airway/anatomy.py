"""The anatomy of the phantom: the per-generation dimensions (:data:`LEVELS`), the named branches
(:data:`BRANCH_TABLE`), the 18 targets, the phantom's settings (:class:`PhantomConfig`) and the
scale that fits the robot (:func:`scale_for_robot`); see :mod:`cwbc.broncho.airway` for the
sources."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..._checks import bounded, validate_fields

__all__ = [
    "DEFAULT_SCALE",
    "Level",
    "LEVELS",
    "BRANCH_TABLE",
    "TARGET_NAMES",
    "PhantomConfig",
    "scale_for_robot",
    "level_of",
]

#: Default phantom / human length ratio for the paper's robot (17 mm body), see :mod:`cwbc.broncho.airway`.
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

    scale: float = bounded(DEFAULT_SCALE, gt=0)
    points_per_branch: int = bounded(4, ge=2, integer=True)
    length_jitter: float = bounded(0.15, ge=0, le=0.5)
    diameter_jitter: float = bounded(0.10, ge=0, le=0.5)
    angle_jitter_deg: float = bounded(8.0, ge=0, le=45, unit="degrees")
    azimuth_jitter_deg: float = bounded(20.0, ge=0, le=90, unit="degrees")
    bow: float = bounded(0.05, ge=0, le=0.2)
    subsegmental: bool = True
    taper: float = bounded(0.95, gt=0, le=1)
    trachea_fraction: float = bounded(0.5, gt=0, le=1)

    def __post_init__(self) -> None:
        validate_fields(self, "PhantomConfig.")


def scale_for_robot(
    body_diameter: float,
    clearance: float = 0.002,
    segmental_diameter_mm: float | None = None,
    diameter_jitter: float = 0.10,
    taper: float = 0.95,
) -> float:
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


def level_of(name: str) -> str:
    """The anatomical level ("trachea", "main", "lobar", "segmental", "subsegmental") of a
    generated branch name."""
    for n, _p, level, *_ in BRANCH_TABLE:
        if n == name:
            return level
    if name[:-1] in TARGET_NAMES and name[-1] in "ab":
        return "subsegmental"
    raise ValueError(f"{name!r} is not a branch name of the generated phantom")
