"""Validation of what the controllers are given: step inputs, run-time bounds, seeds, numbers.

One implementation for every controller in :mod:`cwbc.control`, so they accept and refuse the
same inputs with the same messages.  Each error names the field and the accepted range or
shape.  Shapes: T horizon, nq actuation size, m backbone points.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from .._checks import check_finite, check_range, float_array
from ..experiment import check_seed
from ..geometry import ObstacleLike, ObstacleSet, SDFObstacle, as_obstacle_set
from ..robot import RobotSpec

__all__ = [
    "validate_instance",
    "validate_seed",
    "validate_number",
    "validate_q",
    "validate_bounds",
    "validate_tip_ref",
    "validate_shape_ref",
    "validate_obstacles",
    "validate_step",
    "max_step_for_toml",
]

#: Tolerance (m) of the limit check on the applied actuation: a measured or integrated ``q`` may
#: sit a round-off outside the limits; it is clamped back in.
Q_TOL = 1e-9

_T = TypeVar("_T")


def validate_instance(value: object, cls: type[_T], name: str) -> _T:
    """``value`` when it is a ``cls``, else ``ValueError`` ("config must be an MPPIConfig, got
    dict")."""
    if not isinstance(value, cls):
        n = cls.__name__
        acronym = len(n) > 1 and n[:2].isupper()
        article = "an" if n[0] in "AEIOU" or (acronym and n[0] in "FHLMNRSX") else "a"
        raise ValueError(f"{name} must be {article} {n}, got {type(value).__name__}")
    return value


#: ``seed`` as an int >= 0 (numpy integers accepted, bools refused), else ``ValueError``.
validate_seed = check_seed


def validate_number(
    v: Any, name: str, lo: float | None = None, hi: float | None = None, open_lo: bool = False
) -> float:
    """``v`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` when ``open_lo``; a None end is
    unbounded), else ``ValueError`` naming ``name`` and the range (:func:`~cwbc._checks.check_range`)."""
    return check_range(v, name, -math.inf if lo is None else lo, math.inf if hi is None else hi, lo_open=open_lo)


def validate_q(spec: RobotSpec, q: ArrayLike, name: str = "q") -> np.ndarray:
    """The applied actuation ``q`` as a float array (nq,) inside the robot's limits.

    Entries up to :data:`Q_TOL` outside the limits are clamped in; farther out, a wrong shape
    or a NaN raise ``ValueError`` naming the entry and its range."""
    q = spec.validate_q(q, name)
    if q.shape != (spec.nq,):
        raise ValueError(f"{name} must have shape ({spec.nq},) (one actuation vector), got {q.shape}")
    return np.clip(spec.check(q, name, tol=Q_TOL), spec.q_min, spec.q_max)


def validate_bounds(
    spec: RobotSpec, q_min: ArrayLike | None = None, q_max: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Run-time actuation bounds ``(q_min, q_max)``, each a new float array (nq,).

    ``None`` is the robot's limit on that side.  Both must be (nq,), finite, inside the robot's
    hardware limits, and ``q_min <= q_max`` entry by entry (equal freezes an entry); otherwise
    ``ValueError`` naming the first offending entry."""
    lo = spec.q_min.copy() if q_min is None else spec.validate_q(q_min, "q_min").copy()
    hi = spec.q_max.copy() if q_max is None else spec.validate_q(q_max, "q_max").copy()
    if lo.shape != (spec.nq,) or hi.shape != (spec.nq,):
        raise ValueError(f"q_min and q_max must have shape ({spec.nq},), got {lo.shape} and {hi.shape}")
    spec.check(lo, "q_min")
    spec.check(hi, "q_max")
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"q_min[{j}] ({spec.q_labels()[j]}) = {lo[j]:.6g} m is above q_max[{j}] = {hi[j]:.6g} m; "
            f"bounds must satisfy q_min <= q_max"
        )
    return lo, hi


def _per_step(
    ref: ArrayLike, T: int | None, point: tuple[int, ...], name: str, accepted: str, meaning: str
) -> np.ndarray:
    """``ref`` as a (T, *point) float array; one ``point``-shaped value is held over the horizon
    (T None: any number of steps >= 1, one value becomes (1, *point)).  ``accepted`` spells the
    shapes for the messages, ``meaning`` what the entries are."""
    r = float_array(ref, name, f"an array of numbers with shape {accepted}")
    if r.shape == point:
        r = r[None] if T is None else np.broadcast_to(r, (T,) + point)
    ok = r.ndim == len(point) + 1 and r.shape[1:] == point and r.shape[0] >= 1 if T is None else r.shape == (T,) + point
    if not ok:
        raise ValueError(f"{name} must have shape {meaning}, got shape {r.shape}")
    return check_finite(r, name)


def validate_tip_ref(tip_ref: ArrayLike, T: int | None, name: str = "tip_ref") -> np.ndarray:
    """``tip_ref`` as a (T, 3) float array, metres; a single point (3,) is held over the horizon.

    ``T`` None accepts any number of steps >= 1 (a point becomes (1, 3))."""
    want = "T" if T is None else str(T)
    return _per_step(
        tip_ref,
        T,
        (3,),
        name,
        f"({want}, 3) (metres)",
        f"({want}, 3) (one tip target per horizon step, metres) or (3,)",
    )


def validate_shape_ref(
    shape_ref: ArrayLike | None, T: int | None, m: int, name: str = "shape_ref"
) -> np.ndarray | None:
    """``shape_ref`` as a (T, m, 3) float array (an (m, 3) backbone is held over the horizon), or
    ``None``.  ``T`` None accepts any number of steps >= 1 (a backbone becomes (1, m, 3))."""
    if shape_ref is None:
        return None
    want = "T" if T is None else str(T)
    return _per_step(
        shape_ref,
        T,
        (m, 3),
        name,
        f"({m}, 3) or ({want}, {m}, 3)",
        f"({m}, 3) or ({want}, {m}, 3) (backbone points as the controller's points_per_segment gives them, metres)",
    )


def validate_obstacles(obstacles: ObstacleLike, T: int) -> ObstacleSet | SDFObstacle | None:
    """``obstacles`` (None, Sphere, Capsule, a list of them, ObstacleSet or SDFObstacle) as an
    ObstacleSet, an SDFObstacle or None; an ObstacleSet must be static (batch shape ()) or give
    the obstacles at each horizon step (batch shape (T,))."""
    obs = as_obstacle_set(obstacles)
    if obs is not None and obs.batch_shape not in ((), (T,)):
        raise ValueError(
            f"obstacles must be static (batch shape ()) or given per horizon step (batch shape "
            f"({T},)), got batch shape {obs.batch_shape}"
        )
    return obs


def validate_step(
    spec: RobotSpec,
    q: ArrayLike,
    tip_ref: ArrayLike,
    shape_ref: ArrayLike | None,
    obstacles: ObstacleLike,
    T: int,
    m: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, ObstacleSet | SDFObstacle | None]:
    """The inputs of a horizon controller's step: ``q (nq,)`` (:func:`validate_q`), ``tip_ref
    (T, 3)``, ``shape_ref (T, m, 3)`` or None, obstacles (:func:`validate_obstacles`)."""
    return (
        validate_q(spec, q),
        validate_tip_ref(tip_ref, T),
        validate_shape_ref(shape_ref, T, m),
        validate_obstacles(obstacles, T),
    )


def max_step_for_toml(max_step: float | str | None) -> float | str:
    """A config's ``max_step`` as written to TOML/JSON: ``None`` (no trust region) becomes
    ``inf``, since TOML has no null; the configs read ``inf`` back as None."""
    return math.inf if max_step is None else max_step
