"""Moving obstacles: spheres whose centres are functions of time.

A :class:`MovingSpheres` gives centres ``(..., k, 3)`` at times ``(...)``; :meth:`MovingSpheres.at`
turns them into an :class:`~cwbc.geometry.ObstacleSet` with the times' batch shape (e.g. one
position per step of a controller's horizon), so distances and normals are the set's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._checks import vec3
from .sets import ObstacleSet

__all__ = ["OscillatingSphere", "MovingSpheres"]


@dataclass(frozen=True, init=False)
class OscillatingSphere:
    """A sphere whose centre moves as ``center + amplitude sin(2 pi t / period + phase) direction``.

    center, direction : 3-vectors (m; any 3 numbers, stored as read-only float arrays; direction
    is normalised, must lie in the xy-plane so the sphere stays at its height).  amplitude (m)
    >= 0, period (s) > 0, phase (rad), radius (m) > 0.
    """

    center: np.ndarray
    direction: np.ndarray
    amplitude: float
    period: float
    phase: float
    radius: float

    def __init__(
        self, center: ArrayLike, direction: ArrayLike, amplitude: float, period: float, phase: float, radius: float
    ) -> None:
        c = vec3(center, "center")
        d = np.array(vec3(direction, "direction"))
        nd = float(np.linalg.norm(d))
        if nd == 0:
            raise ValueError("direction must be a non-zero 3-vector")
        if abs(d[2]) > 1e-12 * nd:
            raise ValueError(f"direction must lie in the xy-plane (z component 0), got {d.tolist()}")
        d = d / nd
        d.setflags(write=False)
        for name, value, lo in (("amplitude", amplitude, 0.0), ("period", period, None), ("radius", radius, None)):
            v = float(value)
            if not math.isfinite(v) or (v < lo if lo is not None else v <= 0):
                raise ValueError(f"{name} must be {'>= 0' if lo is not None else '> 0'} and finite, got {v}")
            object.__setattr__(self, name, v)
        ph = float(phase)
        if not math.isfinite(ph):
            raise ValueError(f"phase must be finite, got {phase}")
        object.__setattr__(self, "phase", ph)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "direction", d)

    def centers(self, t: ArrayLike) -> np.ndarray:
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

    def centers(self, t: ArrayLike) -> np.ndarray:
        """Centres at times ``t (...,)`` -> ``(..., k, 3)`` (m)."""
        return np.stack([s.centers(t) for s in self.spheres], axis=-2)

    def at(self, t: ArrayLike) -> ObstacleSet:
        """The spheres at times ``t`` (a number, or ``(T,)`` for one position per horizon step)
        as an :class:`ObstacleSet` with batch shape ``t.shape``."""
        return ObstacleSet.moving_spheres(self.centers(t), self.radius)

    def distance(self, points: ArrayLike, t: ArrayLike) -> np.ndarray:
        """Signed distance of points ``(..., *t.shape, m, 3)`` to the spheres at times ``t``,
        ``(..., *t.shape, m)`` (see :meth:`ObstacleSet.signed_distance`)."""
        return self.at(t).signed_distance(points)

    def to_dict(self) -> dict[str, Any]:
        return {"spheres": [s.to_dict() for s in self.spheres]}
