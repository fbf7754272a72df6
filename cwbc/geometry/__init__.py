"""Obstacles and signed distances: the one distance code of controllers, metrics and views.

Spheres and capsules (:mod:`.primitives`), sets of them, static or moving over a horizon
(:mod:`.sets`), time-varying spheres (:mod:`.moving`), fields given by a function or sampled on
a grid (:mod:`.sdf`), and the CasADi forms the gradient MPC builds its clearance constraints
from (:mod:`.symbolic`).  Signed distances are in metres, positive outside an obstacle;
``distance(points (..., 3)) -> (...)`` and ``normal(points (..., 3)) -> (..., 3)`` on every
shape (normals analytic for spheres and capsules, :func:`fd_normals` with the one step
:data:`NORMAL_STEP` for fields).

>>> import numpy as np
>>> from cwbc.geometry import Sphere
>>> round(float(Sphere([0.0, 0.0, 0.1], 0.01).distance([0.0, 0.03, 0.1])), 12)
0.02
"""

from .moving import MovingSpheres, OscillatingSphere
from .primitives import Capsule, Sphere, point_segment_distance, segment_inv_length2
from .sdf import NORMAL_STEP, GridSDF, LazyGridSDF, SDFObstacle, fd_normals
from .sets import ObstacleLike, ObstacleSet, as_obstacle_set, min_expanded_sphere_distance
from .symbolic import (
    SQRT_EPS,
    CasadiMatrix,
    as_casadi_points,
    casadi_capsule_distance,
    casadi_grid_sdf,
    casadi_plane_distance,
    casadi_sphere_distance,
)

__all__ = [
    "Sphere",
    "Capsule",
    "point_segment_distance",
    "segment_inv_length2",
    "ObstacleSet",
    "ObstacleLike",
    "as_obstacle_set",
    "min_expanded_sphere_distance",
    "SDFObstacle",
    "GridSDF",
    "LazyGridSDF",
    "fd_normals",
    "NORMAL_STEP",
    "MovingSpheres",
    "OscillatingSphere",
    "SQRT_EPS",
    "CasadiMatrix",
    "as_casadi_points",
    "casadi_sphere_distance",
    "casadi_capsule_distance",
    "casadi_plane_distance",
    "casadi_grid_sdf",
]
