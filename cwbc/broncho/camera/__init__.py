"""A pinhole camera at the robot's tip: depth and shaded images of the airway lumen, and a
simulated monocular depth estimator.

The package: :mod:`~cwbc.broncho.camera.pinhole` (the camera model, its pose, the frame
conventions), :mod:`~cwbc.broncho.camera.render` (ray casting the lumen: depth and the shaded
image) and :mod:`~cwbc.broncho.camera.monocular` (the simulated monocular depth estimate).
"""

from .monocular import MonocularDepth, MonocularDepthSequence
from .pinhole import CameraPose, PinholeCamera, camera_pose_from_tip
from .render import RENDER_METHODS, DepthFrame, render_depth, sdf_normals

__all__ = [
    "PinholeCamera",
    "CameraPose",
    "camera_pose_from_tip",
    "DepthFrame",
    "render_depth",
    "sdf_normals",
    "MonocularDepth",
    "MonocularDepthSequence",
    "RENDER_METHODS",
]
