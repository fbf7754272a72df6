"""Lumen detection in tip-camera depth images, lumen centreline estimates and short path plans.

What this package does
----------------------
A bronchoscope's tip camera looks down the airway.  Far lumen is *deep* (and dark in the
shaded image); the wall is near.  A detector finds the openings ahead (one in a straight
branch, two at a bifurcation) as :class:`Detection` boxes with a centre pixel; the
navigation turns a detection into a *direction* (:func:`bearing`, :func:`estimate_centerline`),
picks the opening of its route (:func:`select_detection`) and plans a smooth tip path toward it
(:func:`plan_path`).

* :class:`ClassicalLumenDetector` -- deep regions of the depth image, found over a hierarchy of
  depth thresholds (no training, no data).
* :class:`OnnxLumenDetector` -- a trained detector (e.g. a YOLO exported to ONNX) run with
  ``onnxruntime`` (an optional package, imported only when used).
* :func:`make_detector` picks one by name.

The depth scale is unknown: everything here is scale-free
----------------------------------------------------------
The depth image comes from a monocular depth estimator, whose global scale is unknown
(0.5-2x between sequences, see :class:`cwbc.broncho.camera.MonocularDepth`).  Everything the
navigation uses from this package is therefore **scale-free**: the classical detector divides
the depth by its median before thresholding (so multiplying the depth image by any positive
factor gives exactly the same detections), :func:`bearing` is a unit ray through the
detection centre (no depth at all), and the points of :func:`lumen_points` /
:func:`estimate_centerline` all scale with the unknown factor, so their *direction*
(:func:`centerline_direction`) is scale-free while their distances are not.  A metric path
(:func:`plan_path` with ``centerline=``) needs the centreline rescaled first by a metric cue
(a known airway radius, the robot's own insertion odometry, ...); :func:`plan_path` without a
centreline needs only directions and a length chosen by the caller.

Conventions
-----------
Camera frame as in OpenCV: x right, y down, z forward (the optical axis); ``K`` is the 3x3
intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (or any object with a ``.K``
attribute, such as :class:`~cwbc.broncho.camera.PinholeCamera`).  Pixel ``(u, v)`` is
(column, row); the pixel in column ``i``, row ``j`` has its centre at ``(u, v) = (i, j)``, so
an image of width W spans ``u`` in ``[-0.5, W - 0.5]``.  Depth is **z-depth** (distance along
the optical axis, not along the ray): a pixel ``(u, v)`` with depth ``z`` back-projects to
``z * K^-1 [u, v, 1]``.  Boxes are ``(u0, v0, u1, v1)`` with ``u0 < u1``, ``v0 < v1``, in
the same pixel coordinates, enclosing whole pixels (a one-pixel region at ``(i, j)`` has the
box ``(i - 0.5, j - 0.5, i + 0.5, j + 0.5)``).  Rotations are world_from_camera.

Shapes: images ``(H, W)``; points ``(n, 3)``; paths ``(n, 3)``.

Bad input (wrong shapes, NaN or inf, non-positive depth, empty images, parameters out of
range) raises ``ValueError`` naming the argument and the accepted range.

The package: :mod:`~cwbc.broncho.lumen.detection` (:class:`Detection`, the detector protocol,
input checks), :mod:`~cwbc.broncho.lumen.classical` and :mod:`~cwbc.broncho.lumen.onnx_detector`
(the two detectors), :mod:`~cwbc.broncho.lumen.registry` (:func:`make_detector`),
:mod:`~cwbc.broncho.lumen.geometry` (back-projection, centreline, bearing) and
:mod:`~cwbc.broncho.lumen.planning` (the path plan and the operator's choice).
"""

from .classical import ClassicalLumenDetector
from .detection import Detection, LumenDetector
from .geometry import back_project, bearing, centerline_direction, estimate_centerline, lumen_points
from .onnx_detector import OnnxLumenDetector, decode_detections
from .planning import plan_path, select_detection
from .registry import make_detector

__all__ = [
    "Detection",
    "LumenDetector",
    "ClassicalLumenDetector",
    "OnnxLumenDetector",
    "make_detector",
    "back_project",
    "lumen_points",
    "estimate_centerline",
    "centerline_direction",
    "bearing",
    "plan_path",
    "select_detection",
    "decode_detections",
]
