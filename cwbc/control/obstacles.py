"""Obstacle geometry for the controllers: re-exported from :mod:`cwbc.geometry`, its home."""

from ..geometry import Capsule, ObstacleLike, ObstacleSet, SDFObstacle, Sphere, as_obstacle_set, point_segment_distance

__all__ = ["Sphere", "Capsule", "ObstacleSet", "SDFObstacle", "as_obstacle_set", "point_segment_distance", "ObstacleLike"]
