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

The moving spheres are :class:`cwbc.geometry.MovingSpheres` of
:class:`cwbc.geometry.OscillatingSphere` (re-exported here).  Representation for the runner:
plain arrays -- centres ``(..., k, 3)`` and radii ``(k,)`` (metres); :func:`to_controller_obstacles`
converts a horizon of centres into the controller's obstacle set
(:class:`cwbc.geometry.ObstacleSet`, batch shape ``(T,)``).

Clearance: the distance from the backbone *curve* to the sphere *surfaces*,
``min_{points, spheres} (|p - c| - radius)`` (negative inside a sphere), evaluated on a
densely sampled backbone (the runner uses 50 points per segment, not the controller's cost
points); the robot's own body radius is not subtracted.  The distances are the controllers'
own, :meth:`cwbc.geometry.ObstacleSet.distances`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import MovingSpheres, ObstacleSet, OscillatingSphere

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


def sphere_clearance(points: ArrayLike, centers: ArrayLike, radius: ArrayLike, per_sphere: bool = False) -> np.ndarray:
    """Smallest distance from a set of points to the surfaces of spheres.

    points : (..., M, 3), centers : (..., k, 3) (same leading dimensions), radius : (k,).
    Returns ``(...,)``, the minimum over points and spheres of ``|p - c| - radius`` (m, negative
    inside a sphere); with ``per_sphere=True`` returns ``(..., k)`` (minimum over points only).
    The distances are the controller's: :meth:`cwbc.geometry.ObstacleSet.distances`, so the
    clearance a run reports is the distance its controller's barrier sees.
    """
    obs = ObstacleSet(sphere_centers=centers, sphere_radii=radius)
    d: np.ndarray = obs.distances(points).min(axis=-2)  # (..., k)
    return d if per_sphere else d.min(axis=-1)


def to_controller_obstacles(centers: ArrayLike, radius: ArrayLike) -> ObstacleSet:
    """Convert a horizon of sphere centres into the controller's obstacle set.

    centers : (T, k, 3) positions over the controller's horizon; radius : (k,).  Returns a
    :class:`cwbc.geometry.ObstacleSet` with batch shape ``(T,)``.
    """
    return ObstacleSet.moving_spheres(np.asarray(centers, dtype=float), np.asarray(radius, dtype=float))
