"""Moving spherical obstacles for the dynamic-obstacle scenario, and the clearance metric.

The scenario (our concrete choice; the paper only says "two moving obstacles"): the tip
tracks a circle of radius 0.05 m at z = 0.13 m while two spheres oscillate sinusoidally along
straight lines in horizontal planes (the xy-plane at two different heights), with random
phases per trial:

* sphere A: radius 0.01 m, centre ``(0.035, 0, 0.06) + 0.03 sin(2 pi t / 6 s + phi_A) (0, 1, 0)``
* sphere B: radius 0.01 m, centre ``(-0.04, 0, 0.10) + 0.03 sin(2 pi t / 4 s + phi_B) (0, 1, 0)``

Both start at least 0.025 m from the straight robot's axis.  They pass where a body bent to
reach the circle would naturally lie, so keeping the 0.02 m clearance requires reshaping the
body, not only moving the tip.

Representation: plain arrays -- centres ``(..., k, 3)`` and radii ``(k,)`` (metres) -- so the
runner needs nothing else; :func:`to_controller_obstacles` converts a horizon of centres into
the controller's obstacle set (``cwbc.control.obstacles.ObstacleSet``, batch shape ``(T,)``).

Clearance: the distance from the backbone *curve* to the sphere *surfaces*,
``min_{points, spheres} (|p - c| - radius)`` (negative inside a sphere), evaluated on a
densely sampled backbone (the runner uses 50 points per segment, not the controller's cost
points); the robot's own body radius is not subtracted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

__all__ = [
    "OscillatingSphere",
    "MovingSpheres",
    "dynamic_obstacles",
    "sphere_clearance",
    "to_controller_obstacles",
    "CLEARANCE_THRESHOLD",
]

#: The paper's safety distance between the backbone and any obstacle surface (m).
CLEARANCE_THRESHOLD = 0.02


def _vec3(value: Any, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers (metres), got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class OscillatingSphere:
    """A sphere whose centre moves as ``center + amplitude sin(2 pi t / period + phase) direction``.

    center, direction : 3-vectors (m; direction is normalised, must lie in the xy-plane so the
    sphere stays at its height).  amplitude (m) >= 0, period (s) > 0, phase (rad), radius (m) > 0.
    """

    center: np.ndarray
    direction: np.ndarray
    amplitude: float
    period: float
    phase: float
    radius: float

    def __post_init__(self) -> None:
        c = _vec3(self.center, "center")
        d = np.array(_vec3(self.direction, "direction"))
        nd = float(np.linalg.norm(d))
        if nd == 0:
            raise ValueError("direction must be a non-zero 3-vector")
        if abs(d[2]) > 1e-12 * nd:
            raise ValueError(f"direction must lie in the xy-plane (z component 0), got {d.tolist()}")
        d = d / nd
        d.setflags(write=False)
        for name, lo in (("amplitude", 0.0), ("period", None), ("radius", None)):
            v = float(getattr(self, name))
            if not math.isfinite(v) or (v < lo if lo is not None else v <= 0):
                raise ValueError(f"{name} must be {'>= 0' if lo is not None else '> 0'} and finite, got {v}")
            object.__setattr__(self, name, v)
        ph = float(self.phase)
        if not math.isfinite(ph):
            raise ValueError(f"phase must be finite, got {self.phase}")
        object.__setattr__(self, "phase", ph)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "direction", d)

    def centers(self, t: Any) -> np.ndarray:
        """Centre positions at times ``t (...,)`` -> ``(..., 3)`` (m)."""
        t = np.asarray(t, dtype=float)
        s = self.amplitude * np.sin(2 * math.pi * t / self.period + self.phase)
        return self.center + s[..., None] * self.direction

    def to_dict(self) -> dict[str, Any]:
        return {
            "center": self.center.tolist(),
            "direction": self.direction.tolist(),
            "amplitude": self.amplitude,
            "period": self.period,
            "phase": self.phase,
            "radius": self.radius,
        }


@dataclass(frozen=True)
class MovingSpheres:
    """A set of ``k`` moving spheres; ``centers(t)`` -> ``(..., k, 3)``, ``radius`` -> ``(k,)``."""

    spheres: tuple[OscillatingSphere, ...]

    def __post_init__(self) -> None:
        sp = tuple(self.spheres)
        if not sp or not all(isinstance(s, OscillatingSphere) for s in sp):
            raise ValueError("spheres must be a non-empty sequence of OscillatingSphere")
        object.__setattr__(self, "spheres", sp)

    @property
    def k(self) -> int:
        return len(self.spheres)

    @property
    def radius(self) -> np.ndarray:
        """Radii, shape (k,) (m)."""
        return np.array([s.radius for s in self.spheres])

    def centers(self, t: Any) -> np.ndarray:
        """Centres at times ``t (...,)`` -> ``(..., k, 3)`` (m)."""
        return np.stack([s.centers(t) for s in self.spheres], axis=-2)

    def to_dict(self) -> dict[str, Any]:
        return {"spheres": [s.to_dict() for s in self.spheres]}


def dynamic_obstacles(rng: np.random.Generator | None = None) -> MovingSpheres:
    """The two oscillating spheres of the dynamic-obstacle scenario (see the module docstring).

    Phases are drawn uniformly in ``[0, 2 pi)`` from ``rng``; ``rng=None`` gives zero phases.
    """
    ph = rng.uniform(0.0, 2 * math.pi, size=2) if rng is not None else np.zeros(2)
    return MovingSpheres(
        spheres=(
            OscillatingSphere(
                center=(0.035, 0.0, 0.06), direction=(0, 1, 0), amplitude=0.03, period=6.0, phase=ph[0], radius=0.01
            ),
            OscillatingSphere(
                center=(-0.04, 0.0, 0.10), direction=(0, 1, 0), amplitude=0.03, period=4.0, phase=ph[1], radius=0.01
            ),
        )
    )


def sphere_clearance(points: Any, centers: Any, radius: Any, per_sphere: bool = False) -> np.ndarray:
    """Smallest distance from a set of points to the surfaces of spheres.

    points : (..., M, 3), centers : (..., k, 3) (same leading dimensions), radius : (k,).
    Returns ``(...,)``, the minimum over points and spheres of ``|p - c| - radius`` (m, negative
    inside a sphere); with ``per_sphere=True`` returns ``(..., k)`` (minimum over points only).
    """
    p = np.asarray(points, dtype=float)
    c = np.asarray(centers, dtype=float)
    r = np.asarray(radius, dtype=float)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., M, 3), got {p.shape}")
    if c.ndim < 2 or c.shape[-1] != 3 or r.shape != c.shape[-2:-1]:
        raise ValueError(f"centers must have shape (..., k, 3) and radius (k,), got {c.shape} and {r.shape}")
    d = np.linalg.norm(p[..., :, None, :] - c[..., None, :, :], axis=-1) - r  # (..., M, k)
    d = d.min(axis=-2)
    return d if per_sphere else d.min(axis=-1)


def to_controller_obstacles(centers: Any, radius: Sequence[float]) -> Any:
    """Convert a horizon of sphere centres into the controller's obstacle set.

    centers : (T, k, 3) positions over the controller's horizon; radius : (k,).  Returns a
    ``cwbc.control.obstacles.ObstacleSet`` with batch shape ``(T,)``.  Imported lazily so this
    module works without the controller package.
    """
    from cwbc.control.obstacles import ObstacleSet  # noqa: PLC0415 (lazy on purpose)

    return ObstacleSet.moving_spheres(np.asarray(centers, dtype=float), np.asarray(radius, dtype=float))
