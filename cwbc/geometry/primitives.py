"""Static primitives: spheres and capsules, their signed distances and analytic normals.

A *signed distance* is measured from a point to an obstacle's **surface**: positive outside,
zero on the surface, negative inside (metres).  The *normal* at a point is the unit gradient of
the signed distance there (it points away from the obstacle); it is zero where the gradient is
undefined (a sphere's centre, a capsule's axis).

Shapes: points ``(..., 3)`` give distances ``(...)`` and normals ``(..., 3)``; every function
accepts any leading batch dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from . import _checks
from .symbolic import CasadiMatrix, casadi_capsule_distance, casadi_sphere_distance

__all__ = ["Sphere", "Capsule", "point_segment_distance", "segment_inv_length2"]


@dataclass(frozen=True, init=False)
class Sphere:
    """A static sphere: ``center`` (3,) and ``radius`` (>= 0), metres.  ``center`` is any 3
    numbers, stored as a read-only float array."""

    center: np.ndarray
    radius: float

    def __init__(self, center: ArrayLike, radius: float) -> None:
        object.__setattr__(self, "center", _checks.vec3(center, "Sphere.center"))
        object.__setattr__(self, "radius", _checks.radius(radius, "Sphere.radius"))

    def signed_distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance from points ``(..., 3)`` to the surface, shape ``(...,)``."""
        p = _checks.check_points(points, "points", min_ndim=1)
        return np.linalg.norm(p - self.center, axis=-1) - self.radius

    distance = signed_distance

    def normal(self, points: ArrayLike) -> np.ndarray:
        """Outward unit normal ``(p - c) / |p - c|`` at points ``(..., 3)``, shape ``(..., 3)``
        (zero at the centre)."""
        p = _checks.check_points(points, "points", min_ndim=1)
        return _checks.unit(p - self.center)

    def casadi_distance(self, p: CasadiMatrix) -> CasadiMatrix:
        """CasADi signed distance of ``p`` (SX/MX/DM, (3, 1) or (3, n)) -> (1, n); see
        :func:`cwbc.geometry.casadi_sphere_distance`."""
        return casadi_sphere_distance(p, self.center, self.radius)


@dataclass(frozen=True, init=False)
class Capsule:
    """A static capsule: the set of points within ``radius`` of the segment ``a``-``b``.

    ``a == b`` is allowed (a sphere).  Metres; ``a`` and ``b`` are any 3 numbers, stored as
    read-only float arrays.
    """

    a: np.ndarray
    b: np.ndarray
    radius: float

    def __init__(self, a: ArrayLike, b: ArrayLike, radius: float) -> None:
        object.__setattr__(self, "a", _checks.vec3(a, "Capsule.a"))
        object.__setattr__(self, "b", _checks.vec3(b, "Capsule.b"))
        object.__setattr__(self, "radius", _checks.radius(radius, "Capsule.radius"))

    def signed_distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance from points ``(..., 3)`` to the surface, shape ``(...,)``."""
        p = _checks.check_points(points, "points", min_ndim=1)
        return point_segment_distance(p, self.a, self.b) - self.radius

    distance = signed_distance

    def normal(self, points: ArrayLike) -> np.ndarray:
        """Outward unit normal at points ``(..., 3)``: from the closest point of the segment to
        the point, shape ``(..., 3)`` (zero on the segment)."""
        p = _checks.check_points(points, "points", min_ndim=1)
        return _checks.unit(_segment_offset(p, self.a, self.b))

    def casadi_distance(self, p: CasadiMatrix) -> CasadiMatrix:
        """CasADi signed distance of ``p`` (SX/MX/DM, (3, 1) or (3, n)) -> (1, n); see
        :func:`cwbc.geometry.casadi_capsule_distance`."""
        inv = float(segment_inv_length2(self.a, self.b))
        return casadi_capsule_distance(p, self.a, self.b, inv, self.radius)


def segment_inv_length2(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``1 / |b - a|^2`` of segments ``a``-``b`` ``(..., 3)`` -> ``(...)``, 0 for a degenerate
    segment (``a == b``: its closest point is then ``a``)."""
    ab = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    L2 = np.einsum("...i,...i->...", ab, ab)
    return np.divide(1.0, L2, out=np.zeros_like(L2), where=L2 > 0)


def _segment_offset(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vector ``p - closest`` from the closest point of segment ``a``-``b`` to ``p``, ``(..., 3)``."""
    ab = b - a
    ap = p - a
    L2 = np.einsum("...i,...i->...", ab, ab)
    inv = np.divide(1.0, L2, out=np.zeros_like(L2), where=L2 > 0)
    t = np.clip(np.einsum("...i,...i->...", ap, ab) * inv, 0.0, 1.0)
    return ap - t[..., None] * ab


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance from points ``p (..., 3)`` to segments ``a``-``b`` (broadcast, ``(..., 3)``).

    Degenerate segments (``a == b``) give the distance to the point ``a``.
    """
    return np.linalg.norm(_segment_offset(p, a, b), axis=-1)
