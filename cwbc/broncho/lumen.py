"""Lumen detection in tip-camera depth images, lumen centreline estimates and short path plans.

What this module does
---------------------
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
navigation uses from this module is therefore **scale-free**: the classical detector divides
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
"""

from __future__ import annotations

import importlib
import inspect
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Protocol, Sequence, runtime_checkable

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicHermiteSpline, make_interp_spline

from .._checks import check_int, check_range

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

_MIN_SIDE = 4  # smallest accepted image side, pixels


# --------------------------------------------------------------------------- validation
def _as_image(image: Any, name: str, positive: bool) -> np.ndarray:
    """``image`` as a finite float (H, W) array (and > 0 when ``positive``), else ValueError."""
    try:
        a = np.asarray(image, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 2-D array of numbers (H, W), got {type(image).__name__}") from None
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (H, W), got shape {a.shape}")
    if min(a.shape) < _MIN_SIDE:
        raise ValueError(f"{name} must be at least {_MIN_SIDE}x{_MIN_SIDE} pixels, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf ({int(np.sum(~np.isfinite(a)))} pixels); all must be finite")
    if positive and not np.all(a > 0):
        raise ValueError(f"{name} must be a depth image with every pixel > 0, got minimum {a.min():.4g}")
    return a


def _as_vector(v: Any, name: str, n: int = 3, nonzero: bool = False) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} numbers, got {v!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf: {a.tolist()}")
    if nonzero and not np.linalg.norm(a) > 1e-12:
        raise ValueError(f"{name} must be a non-zero vector (it is normalised), got {a.tolist()}")
    return a


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _intrinsics(K: Any) -> np.ndarray:
    """A validated 3x3 intrinsic matrix from ``K`` or from an object's ``.K``."""
    if hasattr(K, "K") and not isinstance(K, np.ndarray):
        K = K.K
    try:
        k = np.asarray(K, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"K must be a 3x3 intrinsic matrix or a camera with .K, got {type(K).__name__}") from None
    if k.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {k.shape}")
    if not np.all(np.isfinite(k)):
        raise ValueError("K contains NaN or inf")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise ValueError(f"K: focal lengths fx = K[0,0] and fy = K[1,1] must be > 0 px, got {k[0, 0]}, {k[1, 1]}")
    if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0.0:
        raise ValueError(f"K must be upper triangular with last row [0, 0, 1], got {k.tolist()}")
    return k


# --------------------------------------------------------------------------- detections
@dataclass(frozen=True)
class Detection:
    """One lumen opening seen in an image.

    ``box`` ``(u0, v0, u1, v1)`` pixels (``u0 < u1``, ``v0 < v1``; see the module's pixel
    convention); ``score`` in ``[0, 1]`` (higher = more confident); ``center`` ``(u, v)`` the
    pixel of the lumen centre (for :class:`ClassicalLumenDetector` the depth-weighted centroid of
    the deepest part of the opening; for a trained detector the box centre); ``label`` the class
    name; ``touches_border`` whether the deepest part of the opening reaches the image border
    (the true lumen centre may then lie outside the image, and ``center`` is biased toward the
    image centre: steer toward it, but do not trust its exact angle).
    """

    box: tuple[float, float, float, float]
    score: float
    center: tuple[float, float]
    label: str = "lumen"
    touches_border: bool = False

    def __post_init__(self) -> None:
        try:
            box = tuple(float(x) for x in self.box)
            center = tuple(float(x) for x in self.center)
        except (TypeError, ValueError):
            raise ValueError(
                f"Detection: box must be 4 numbers and center 2, got {self.box!r}, {self.center!r}"
            ) from None
        if len(box) != 4 or not all(map(math.isfinite, box)) or not (box[0] < box[2] and box[1] < box[3]):
            raise ValueError(
                f"Detection.box must be 4 finite numbers (u0, v0, u1, v1) with u0 < u1, v0 < v1, got {self.box!r}"
            )
        if len(center) != 2 or not all(map(math.isfinite, center)):
            raise ValueError(f"Detection.center must be 2 finite numbers (u, v), got {self.center!r}")
        score = check_range(self.score, "Detection.score", 0.0, 1.0)
        object.__setattr__(self, "box", box)
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "score", score)
        object.__setattr__(self, "touches_border", bool(self.touches_border))


@runtime_checkable
class LumenDetector(Protocol):
    """Anything with ``detect(image (H, W)) -> list[Detection]`` sorted by score, best first."""

    def detect(self, image: np.ndarray) -> list[Detection]: ...


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _nms(dets: list[Detection], iou: float, max_n: int) -> list[Detection]:
    """Greedy non-maximum suppression: best score first, drop boxes overlapping a kept one by > ``iou``."""
    order = sorted(dets, key=lambda d: -d.score)
    kept: list[Detection] = []
    for d in order:
        if all(_iou(d.box, k.box) <= iou for k in kept):
            kept.append(d)
            if len(kept) >= max_n:
                break
    return kept


# --------------------------------------------------------------------- classical detector
@dataclass(frozen=True)
class ClassicalLumenDetector:
    """Lumen openings as the deep regions of a (scale-free) depth estimate.

    Algorithm (all steps scale-free, decided per frame with no learned parameters):

    1. normalise: ``r = depth / median(depth)`` -- the unknown scale cancels exactly; smooth
       ``r`` with a Gaussian of ``smooth_sigma`` pixels (monocular estimates are noisy);
    2. threshold at ``n_levels`` depths spaced geometrically from ``min_ratio`` (the shallowest
       depth, in multiples of the median, that can be lumen) up to ``r_max ** top_fraction``
       relative to it (``r_max`` = the deepest smoothed value); no detection at all when
       ``r_max < min_ratio`` (a wall filling the view);
    3. connected components (``scipy.ndimage.label``, 8-connected) at every level, dropped when
       smaller than ``min_area`` (a fraction of the image); the components form a tree (a
       deeper level's component lies inside one shallower component);
    4. keep the separate ones: walk each tree from its root; where a component holds two or
       more components (big enough) at the next deeper level -- a bifurcation's openings merge
       at a shallow threshold and separate at a deeper one -- each of them that rises at least
       ``min_prominence`` times above the level where they were still merged (the saddle, the
       carina ridge) becomes its own opening (recursively); lesser ones are noise on a plateau
       and are ignored (when none qualifies the walk stops there).  An opening's ``box`` is its
       shallowest component's bounding box; its ``center`` is the centroid of its *deepest*
       component weighted by the depth above that level (the vanishing point of the lumen, the
       direction of the far centreline);
    5. ``score = sqrt(contrast * area)``, ``contrast = 1 - min_ratio / r_peak`` (``r_peak`` the
       opening's deepest normalised depth) and ``area = A / (A + area_half * H * W)`` (``A``
       the box component's pixel count), both in ``[0, 1)``; times ``border_penalty`` when the
       deepest component touches the image border (a lumen half out of view, or a tilted wall
       seen at grazing incidence, whose far side is "deep" too); openings below ``min_score``
       are dropped, then greedy non-maximum suppression (``nms_iou``) and at most
       ``max_detections``.

    Defaults (tuned on 128x128 frames of the airway phantom at 100 degrees field of view, and
    size-independent: areas are fractions of the image, ``smooth_sigma`` is in pixels at 128
    pixels width and scales with the image width):

    * ``min_ratio = 1.6``: the median depth of a tube seen along its axis is about the wall
      depth 40 degrees off-axis; lumen (> 1.6x) is then the cone of rays within ~28 degrees
      of the axis, while a flat wall (uniform z-depth when seen frontally) gives no detection
      up to about 20 degrees of tilt (beyond, its far side is flagged ``touches_border``);
    * ``n_levels = 16`` levels: the depth ratio between consecutive levels is small enough
      (~1.05-1.15) that a carina ridge between two openings is resolved;
    * ``top_fraction = 0.9``: the deepest level sits just below the deepest value (a capped /
      saturated far plateau with noise would otherwise fragment into spurious openings);
    * ``min_area = 0.002`` (33 pixels at 128x128): the far opening of a main bronchus seen
      from 15 cm up the trachea is about 40 pixels; smaller blobs are mostly noise;
    * ``min_prominence = 1.15``: the 5 % correlated noise of the monocular model makes bumps of
      a few percent on a saturated far plateau; a carina ridge in view is at least ~1.3x
      shallower than the openings beside it;
    * ``area_half = 0.02``;
    * ``smooth_sigma = 1.0`` pixel; ``border_penalty = 0.5``; ``min_score = 0.1``;
      ``nms_iou = 0.5``; ``max_detections = 6``.
    """

    min_ratio: float = 1.6
    n_levels: int = 16
    top_fraction: float = 0.9
    min_area: float = 0.002
    min_prominence: float = 1.15
    area_half: float = 0.02
    smooth_sigma: float = 1.0
    border_penalty: float = 0.5
    min_score: float = 0.1
    nms_iou: float = 0.5
    max_detections: int = 6

    def __post_init__(self) -> None:
        p = "ClassicalLumenDetector."
        object.__setattr__(self, "min_ratio", check_range(self.min_ratio, p + "min_ratio", 1.0, lo_open=True))
        object.__setattr__(self, "n_levels", check_int(self.n_levels, p + "n_levels", 2))
        object.__setattr__(self, "top_fraction",
                           check_range(self.top_fraction, p + "top_fraction", 0.0, 1.0, lo_open=True))
        object.__setattr__(self, "min_area", check_range(self.min_area, p + "min_area", 0.0, 1.0, lo_open=True))
        object.__setattr__(self, "min_prominence",
                           check_range(self.min_prominence, p + "min_prominence", 1.0, 100.0))
        object.__setattr__(self, "area_half", check_range(self.area_half, p + "area_half", 0.0, 1.0, lo_open=True))
        object.__setattr__(self, "smooth_sigma", check_range(self.smooth_sigma, p + "smooth_sigma", 0.0, 20.0))
        object.__setattr__(self, "border_penalty", check_range(self.border_penalty, p + "border_penalty", 0.0, 1.0))
        object.__setattr__(self, "min_score", check_range(self.min_score, p + "min_score", 0.0, 1.0))
        object.__setattr__(self, "nms_iou", check_range(self.nms_iou, p + "nms_iou", 0.0, 1.0))
        object.__setattr__(self, "max_detections", check_int(self.max_detections, p + "max_detections", 1))

    def levels(self, r_max: float) -> np.ndarray:
        """The normalised-depth thresholds for a frame whose deepest normalised value is ``r_max``."""
        lo = self.min_ratio
        hi = max(lo, lo * (r_max / lo) ** self.top_fraction)
        return lo * (hi / lo) ** np.linspace(0.0, 1.0, self.n_levels)

    def detect(self, image: Any) -> list[Detection]:
        """Openings in ``image`` ``(H, W)``, a depth estimate of unknown scale (every pixel > 0);
        sorted by score, best first (possibly empty)."""
        d = _as_image(image, "image", positive=True)
        H, W = d.shape
        r = d / np.median(d)
        sigma = self.smooth_sigma * W / 128.0
        rs = ndimage.gaussian_filter(r, sigma, mode="nearest") if sigma > 0 else r
        r_max = float(rs.max())
        if r_max < self.min_ratio:
            return []
        levels = self.levels(r_max)
        min_px = max(1, int(math.ceil(self.min_area * H * W)))
        structure = np.ones((3, 3), dtype=bool)

        # component tree: nodes[k] = {label: area}, parent[k][label] = label at level k-1
        labels: list[np.ndarray] = []
        keep: list[set[int]] = []
        parent: list[dict[int, int]] = []
        for k, t in enumerate(levels):
            lab, n = ndimage.label(rs >= t, structure=structure)
            if n == 0:
                break
            area = np.bincount(lab.ravel(), minlength=n + 1)
            sig = {int(j) for j in np.nonzero(area >= min_px)[0] if j > 0}
            if not sig:
                break
            par: dict[int, int] = {}
            if k > 0:
                ids, first = np.unique(lab.ravel(), return_index=True)
                prev = labels[-1].ravel()
                par = {int(j): int(prev[f]) for j, f in zip(ids, first) if j in sig}
                sig = {j for j in sig if par[j] in keep[-1]}
            labels.append(lab)
            keep.append(sig)
            parent.append(par)
            if not sig:
                break
        if not labels:
            return []
        children: list[dict[int, list[int]]] = [dict() for _ in labels]
        for k in range(1, len(labels)):
            for j in keep[k]:
                children[k - 1].setdefault(parent[k][j], []).append(j)

        peak_cache: dict[tuple[int, int], float] = {}

        def peak(k: int, j: int) -> float:
            if (k, j) not in peak_cache:
                peak_cache[(k, j)] = float(ndimage.maximum(rs, labels[k], j))
            return peak_cache[(k, j)]

        openings: list[tuple[int, int, int, int]] = []  # (top level, top label, deep level, deep label)
        stack = [(0, j) for j in sorted(keep[0])]
        while stack:
            k0, j0 = stack.pop()
            k, j = k0, j0
            while True:
                kids = children[k].get(j, [])
                if len(kids) >= 2:  # a split: only openings rising well above the saddle (>= levels[k]) count
                    kids = [c for c in kids if peak(k + 1, c) >= self.min_prominence * levels[k]]
                if len(kids) == 1:
                    k, j = k + 1, kids[0]
                    continue
                if len(kids) >= 2:
                    stack.extend((k + 1, c) for c in sorted(kids))
                    break
                openings.append((k0, j0, k, j))
                break

        dets: list[Detection] = []
        area_half_px = self.area_half * H * W
        for k0, j0, k1, j1 in openings:
            top = labels[k0] == j0
            deep = labels[k1] == j1
            rows = np.nonzero(top.any(axis=1))[0]
            cols = np.nonzero(top.any(axis=0))[0]
            box = (cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5)
            vv, uu = np.nonzero(deep)
            w = rs[vv, uu] - levels[k1] + 1e-9
            center = (float(np.sum(w * uu) / np.sum(w)), float(np.sum(w * vv) / np.sum(w)))
            r_peak = float(rs[top].max())
            contrast = max(0.0, 1.0 - self.min_ratio / r_peak)
            a = float(top.sum())
            area = a / (a + area_half_px)
            border = bool(deep[0].any() or deep[-1].any() or deep[:, 0].any() or deep[:, -1].any())
            score = math.sqrt(contrast * area) * (self.border_penalty if border else 1.0)
            if score >= self.min_score and score > 0:
                dets.append(Detection(box, min(1.0, score), center, "lumen", border))
        return _nms(dets, self.nms_iou, self.max_detections)


# ------------------------------------------------------------------------ ONNX detector
def decode_detections(output: Any, input_size: tuple[int, int], image_size: tuple[int, int],
                      score_threshold: float = 0.25, output_format: str = "auto", nms_iou: float = 0.5,
                      class_names: Sequence[str] = ("lumen",), max_detections: int = 100) -> list[Detection]:
    """Detections from a detector network's output, boxes rescaled from the network input to the image.

    ``output`` layouts (``output_format``):

    * ``"boxes"``: ``(N, 6)`` or ``(1, N, 6)`` rows ``[u0, v0, u1, v1, score, class]`` (boxes in
      input pixels, corner coordinates: the input spans ``[0, width] x [0, height]``; the usual
      layout of an exported model with its NMS inside);
    * ``"yolov8"``: the raw YOLOv8 head ``(1, 4 + nc, N)`` (or ``(4 + nc, N)``): per anchor
      ``[cx, cy, w, h, class scores...]`` in input pixels; score = the best class score;
      non-maximum suppression (``nms_iou``) is applied here;
    * ``"auto"``: ``"boxes"`` when the last axis has 6 entries, else ``"yolov8"``.

    ``input_size`` and ``image_size`` are ``(height, width)``.  Returned boxes follow this
    module's pixel convention (pixel centres at integer coordinates), clipped to the image;
    ``center`` is the box centre; detections below ``score_threshold`` are dropped; sorted by
    score.  Class ``c`` is labelled ``class_names[c]`` (or ``"class<c>"``).
    """
    a = np.asarray(output, dtype=float)
    if output_format not in ("auto", "boxes", "yolov8"):
        raise ValueError(f"output_format must be 'auto', 'boxes' or 'yolov8', got {output_format!r}")
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"detector output must be (N, 6), (1, N, 6) or (1, 4+nc, N), got shape {np.shape(output)}")
    fmt = output_format if output_format != "auto" else ("boxes" if a.shape[1] == 6 else "yolov8")
    if fmt == "boxes":
        if a.shape[1] != 6:
            raise ValueError(f"'boxes' output must have 6 columns [u0, v0, u1, v1, score, class], got shape {a.shape}")
        boxes, scores, cls = a[:, :4], a[:, 4], a[:, 5]
    else:
        if a.shape[0] < 5:
            raise ValueError(f"'yolov8' output must be (4 + nc, N) with nc >= 1, got shape {a.shape}")
        cxcywh, cs = a[:4].T, a[4:].T
        scores, cls = cs.max(axis=1), cs.argmax(axis=1).astype(float)
        half = cxcywh[:, 2:] / 2.0
        boxes = np.concatenate([cxcywh[:, :2] - half, cxcywh[:, :2] + half], axis=1)
    ok = np.all(np.isfinite(boxes), axis=1) & np.isfinite(scores) & (scores >= score_threshold)
    (hin, win), (him, wim) = input_size, image_size
    sx, sy = wim / win, him / hin
    out: list[Detection] = []
    for b, s, c in zip(boxes[ok], scores[ok], cls[ok]):
        u0 = float(np.clip(b[0] * sx, 0.0, wim)) - 0.5
        u1 = float(np.clip(b[2] * sx, 0.0, wim)) - 0.5
        v0 = float(np.clip(b[1] * sy, 0.0, him)) - 0.5
        v1 = float(np.clip(b[3] * sy, 0.0, him)) - 0.5
        if not (u1 > u0 and v1 > v0):
            continue
        ci = int(round(float(c))) if np.isfinite(c) else 0
        label = class_names[ci] if 0 <= ci < len(class_names) else f"class{ci}"
        out.append(Detection((u0, v0, u1, v1), float(np.clip(s, 0.0, 1.0)), ((u0 + u1) / 2, (v0 + v1) / 2), label,
                             bool(u0 <= -0.5 or v0 <= -0.5 or u1 >= wim - 0.5 or v1 >= him - 0.5)))
    if fmt == "yolov8":
        return _nms(out, nms_iou, max_detections)
    return sorted(out, key=lambda d: -d.score)[:max_detections]


_NORMALIZATIONS = ("minmax", "median", "none")


class OnnxLumenDetector:
    """A trained lumen detector (e.g. YOLOv8 exported to ONNX) run with ``onnxruntime``.

    ``onnxruntime`` is optional (not a dependency of cwbc): ``pip install onnxruntime``.

    Input tensor fed to the model: ``(1, channels, height, width)`` float32 with
    ``(height, width) = input_size``; the image ``(H, W)`` (a depth estimate or the shaded
    intensity image) is resized bilinearly to the input size, normalised to ``[0, 1]`` by
    ``normalization`` -- ``"minmax"`` (``(x - min) / (max - min)`` per frame: scale- and
    offset-free, the default for depth of unknown scale), ``"median"`` (``x / (4 median)``
    clipped to ``[0, 1]``: scale-free, keeps the depth ratios) or ``"none"`` (the image is
    already in ``[0, 1]``, e.g. intensity) -- and repeated ``channels`` (1 or 3) times.

    Output: see :func:`decode_detections` (``(N, 6)`` rows ``[u0, v0, u1, v1, score, class]``
    in input pixels, or the raw YOLOv8 ``(1, 4 + nc, N)`` layout); boxes are rescaled to the
    image size.

    Args:
        path: the ``.onnx`` file (ignored when ``session`` is given).
        input_size: ``(height, width)`` of the model input, pixels.
        score_threshold: in ``[0, 1]``.
        normalization: ``"minmax"``, ``"median"`` or ``"none"``.
        channels: 1 or 3.
        output_format: ``"auto"``, ``"boxes"`` or ``"yolov8"``.
        nms_iou: overlap above which the raw YOLOv8 layout's lower-scored boxes are dropped.
        class_names: label per class index.
        providers: onnxruntime execution providers (default: CPU).
        session: an already built ``onnxruntime.InferenceSession`` or any object with
            ``get_inputs()`` and ``run(None, feeds)`` (for tests and custom runtimes).

    Raises ``FileNotFoundError`` naming the path when the file does not exist and
    ``ImportError`` (telling to ``pip install onnxruntime``) when onnxruntime is missing.
    """

    def __init__(self, path: str | os.PathLike[str] | None = None, input_size: tuple[int, int] = (128, 128),
                 score_threshold: float = 0.25, normalization: str = "minmax", channels: int = 1,
                 output_format: str = "auto", nms_iou: float = 0.5, class_names: Sequence[str] = ("lumen",),
                 providers: Sequence[str] | None = None, session: Any = None) -> None:
        try:
            hw = tuple(int(x) for x in input_size)
        except (TypeError, ValueError):
            raise ValueError(f"input_size must be (height, width) integers, got {input_size!r}") from None
        if len(hw) != 2 or min(hw) < 1 or any(float(x) != int(x) for x in input_size):
            raise ValueError(f"input_size must be (height, width) positive integers, got {input_size!r}")
        self.input_size: tuple[int, int] = (hw[0], hw[1])
        self.score_threshold = check_range(score_threshold, "score_threshold", 0.0, 1.0)
        if normalization not in _NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {_NORMALIZATIONS}, got {normalization!r}")
        self.normalization = normalization
        if channels not in (1, 3) or isinstance(channels, bool):
            raise ValueError(f"channels must be 1 or 3, got {channels!r}")
        self.channels = int(channels)
        if output_format not in ("auto", "boxes", "yolov8"):
            raise ValueError(f"output_format must be 'auto', 'boxes' or 'yolov8', got {output_format!r}")
        self.output_format = output_format
        self.nms_iou = check_range(nms_iou, "nms_iou", 0.0, 1.0)
        self.class_names = tuple(str(c) for c in class_names)
        self.path: Path | None = None
        if session is None:
            if path is None:
                raise ValueError("OnnxLumenDetector needs path= (the .onnx model file) or session=")
            p = Path(path)
            if not p.is_file():
                raise FileNotFoundError(f"ONNX lumen detector model not found: {str(p)!r} (no such file)")
            try:
                ort = importlib.import_module("onnxruntime")
            except ImportError:
                raise ImportError(
                    "OnnxLumenDetector needs the optional package onnxruntime: pip install onnxruntime "
                    "(or use the classical detector: make_detector('classical'))"
                ) from None
            session = ort.InferenceSession(str(p), providers=list(providers) if providers else ["CPUExecutionProvider"])
            self.path = p
        if not (hasattr(session, "run") and hasattr(session, "get_inputs")):
            raise ValueError("session must have get_inputs() and run(None, feeds) (an onnxruntime.InferenceSession)")
        self.session = session
        self.input_name = session.get_inputs()[0].name

    def preprocess(self, image: Any) -> np.ndarray:
        """The model input ``(1, channels, height, width)`` float32 in ``[0, 1]`` for ``image`` ``(H, W)``."""
        x = _as_image(image, "image", positive=False)
        h, w = self.input_size
        if x.shape != (h, w):
            x = ndimage.zoom(x, (h / x.shape[0], w / x.shape[1]), order=1, mode="nearest", grid_mode=True)
        if self.normalization == "minmax":
            lo, hi = float(x.min()), float(x.max())
            x = (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)
        elif self.normalization == "median":
            med = float(np.median(x))
            if not med > 0:
                raise ValueError(f"normalization='median' needs an image with median > 0, got {med:.4g}")
            x = np.clip(x / (4.0 * med), 0.0, 1.0)
        x = np.clip(x, 0.0, 1.0).astype(np.float32)
        return np.repeat(x[None, None], self.channels, axis=1)

    def detect(self, image: Any) -> list[Detection]:
        """Detections in ``image`` ``(H, W)``, boxes in image pixels, sorted by score."""
        x = _as_image(image, "image", positive=False)
        out = self.session.run(None, {self.input_name: self.preprocess(x)})[0]
        return decode_detections(out, self.input_size, x.shape, self.score_threshold, self.output_format,
                                 self.nms_iou, self.class_names)


_KINDS = {"classical": ClassicalLumenDetector, "onnx": OnnxLumenDetector}


def make_detector(kind: str = "classical", **kwargs: Any) -> LumenDetector:
    """A lumen detector by name: ``"classical"`` (:class:`ClassicalLumenDetector`, keyword
    arguments = its parameters) or ``"onnx"`` (:class:`OnnxLumenDetector`, ``path=...``)."""
    if kind not in _KINDS:
        raise ValueError(f"unknown detector kind {kind!r}; accepted: {', '.join(sorted(_KINDS))}")
    cls = _KINDS[kind]
    if cls is ClassicalLumenDetector:
        names = {f.name for f in fields(ClassicalLumenDetector)}
    else:
        names = set(inspect.signature(OnnxLumenDetector.__init__).parameters) - {"self"}
    unknown = sorted(set(kwargs) - names)
    if unknown:
        raise ValueError(f"unknown {kind} detector setting(s) {unknown}; accepted: {sorted(names)}")
    return cls(**kwargs)


# ------------------------------------------------------------------------------ geometry
def _pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rays ``K^-1 [u, v, 1]`` with z = 1, shape ``u.shape + (3,)``."""
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def back_project(depth: Any, K: Any) -> np.ndarray:
    """Camera-frame points ``(H, W, 3)`` of a z-depth image ``(H, W)``: pixel ``(u, v)`` with
    depth ``z`` -> ``z * K^-1 [u, v, 1]`` (so the point's z equals the depth).  Any depth scale
    carries over to the points."""
    d = _as_image(depth, "depth", positive=True)
    k = _intrinsics(K)
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return _pixel_rays(k, u, v) * d[..., None]


def _check_detection(detection: Any) -> Detection:
    if not isinstance(detection, Detection):
        raise ValueError(f"detection must be a Detection, got {type(detection).__name__}")
    return detection


def lumen_points(depth: Any, K: Any, detection: Detection, quantile: float = 0.5) -> np.ndarray:
    """The deep points inside a detection's box, ``(n, 3)`` camera frame (same unknown scale as
    ``depth``): the pixels whose centres lie in the box (clipped to the image) with depth at or
    above the box's ``quantile`` depth (``quantile`` in ``[0, 1)``; 0 keeps the whole box)."""
    d = _as_image(depth, "depth", positive=True)
    det = _check_detection(detection)
    q = check_range(quantile, "quantile", 0.0, 1.0, hi_open=True)
    H, W = d.shape
    u0, v0, u1, v1 = det.box
    c0, c1 = max(0, math.ceil(u0)), min(W - 1, math.floor(u1))
    r0, r1 = max(0, math.ceil(v0)), min(H - 1, math.floor(v1))
    if c0 > c1 or r0 > r1:
        raise ValueError(f"detection.box {det.box} holds no pixel of the {H}x{W} depth image")
    pts = back_project(d, K)[r0:r1 + 1, c0:c1 + 1].reshape(-1, 3)
    z = pts[:, 2]
    return pts[z >= np.quantile(z, q)]


def _area_weights(P: np.ndarray) -> np.ndarray:
    """Surface area seen by each pixel of a back-projected image ``P (H, W, 3)``: ``|dP/du x dP/dv|``,
    capped at 10x its median (occlusion edges)."""
    Pu = np.gradient(P, axis=1)
    Pv = np.gradient(P, axis=0)
    a = np.linalg.norm(np.cross(Pu, Pv), axis=-1)
    med = np.median(a)
    return np.minimum(a, 10.0 * med) if med > 0 else np.ones_like(a)


def estimate_centerline(depth: Any, K: Any, detection: Detection, n_bins: int = 5,
                        quantile: float = 0.5) -> np.ndarray:
    """The visible part of a lumen's centreline toward an opening, ``(k, 3)`` camera-frame points
    ordered from near to far (``1 <= k <= n_bins``; same unknown scale as ``depth``).

    The deep points of the detection (:func:`lumen_points` with ``quantile``) are split into
    ``n_bins`` equal-width z-depth bins; each bin's point is the centroid of its points weighted
    by the wall area each pixel sees (``|dP/du x dP/dv|`` of the back-projected image).  The
    deep part of a tube is a full ring of wall between two depths (plus the far, saturated
    disc), and a cylinder cut between two parallel planes is point-symmetric about its axis, so
    the area-weighted centroid of each bin lies on the axis even when the tube is tilted (the
    plain pixel centroid would be pulled toward the near side, where pixels see less wall).
    Empty bins are dropped.  The *direction* of the result (:func:`centerline_direction`) is
    scale-free; its positions are not.  Biased when the deep ring is cut by the image border
    (``detection.touches_border``).
    """
    d = _as_image(depth, "depth", positive=True)
    det = _check_detection(detection)
    nb = check_int(n_bins, "n_bins", 1)
    q = check_range(quantile, "quantile", 0.0, 1.0, hi_open=True)
    k = _intrinsics(K)
    H, W = d.shape
    P = back_project(d, k)
    A = _area_weights(P)
    u0, v0, u1, v1 = det.box
    c0, c1 = max(0, math.ceil(u0)), min(W - 1, math.floor(u1))
    r0, r1 = max(0, math.ceil(v0)), min(H - 1, math.floor(v1))
    if c0 > c1 or r0 > r1:
        raise ValueError(f"detection.box {det.box} holds no pixel of the {H}x{W} depth image")
    pts = P[r0:r1 + 1, c0:c1 + 1].reshape(-1, 3)
    w = A[r0:r1 + 1, c0:c1 + 1].ravel()
    z = pts[:, 2]
    m = z >= np.quantile(z, q)
    pts, w, z = pts[m], w[m], z[m]
    edges = np.linspace(z.min(), z.max(), nb + 1)
    idx = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, nb - 1)
    out = []
    for b in range(nb):
        sel = idx == b
        if np.any(sel) and w[sel].sum() > 0:
            out.append(np.sum(pts[sel] * w[sel, None], axis=0) / w[sel].sum())
    return np.array(out)


def centerline_direction(centerline: Any) -> np.ndarray:
    """Unit direction ``(3,)`` of a centreline ``(k, 3)`` (k >= 2): its principal axis (least
    squares line), oriented from the first point toward the last.  Scale-free."""
    c = np.asarray(centerline, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 2:
        raise ValueError(f"centerline must have shape (k, 3) with k >= 2, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("centerline contains NaN or inf")
    x = c - c.mean(axis=0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    if not s[0] > 0:
        raise ValueError("centerline points all coincide; no direction")
    d = vt[0]
    return d if np.dot(d, c[-1] - c[0]) >= 0 else -d


def bearing(detection: Detection, K: Any) -> np.ndarray:
    """Unit ray ``(3,)`` through the detection's centre pixel, camera frame (scale-free)."""
    det = _check_detection(detection)
    k = _intrinsics(K)
    return _unit(_pixel_rays(k, np.array(det.center[0]), np.array(det.center[1])))


# ------------------------------------------------------------------------------ planning
def _resample_arclength(f: Any, t0: float, t1: float, n: int, length: float | None = None,
                        extend: np.ndarray | None = None, dense: int = 4000) -> np.ndarray:
    """``n`` points uniform in arc length along the curve ``f(t)``, ``t`` in ``[t0, t1]``; with
    ``length``, the curve is cut at that arc length, or extended straight along ``extend``."""
    t = np.linspace(t0, t1, dense)
    p = f(t)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    total = s[-1] if length is None else length
    want = np.linspace(0.0, total, n)
    out = np.empty((n, 3))
    inside = want <= s[-1]
    tq = np.interp(want[inside], s, t)
    out[inside] = f(tq)
    if np.any(~inside):
        out[~inside] = p[-1] + (want[~inside] - s[-1])[:, None] * extend[None]
    return out


def plan_path(start: Any, start_tangent: Any, goal_direction: Any, length: float, n: int = 20,
              centerline: Any = None) -> np.ndarray:
    """A smooth tip path ``(n, 3)``, points uniform in arc length, total arc length ``length``.

    Without ``centerline``: a cubic Hermite curve (:class:`scipy.interpolate.CubicHermiteSpline`)
    leaving ``start`` along ``start_tangent`` and arriving along ``goal_direction`` at the point
    ``start + c * goal_direction`` on the goal ray, with end tangents of magnitude ``c``; ``c``
    is chosen so that the arc length is ``length`` (the curve's shape is fixed and scales with
    ``c``).  When ``start_tangent`` is parallel to ``goal_direction`` the path is the straight
    segment to ``start + length * goal_direction``; otherwise it ends a bit nearer (the turn
    costs arc length).

    With ``centerline`` ``(k, 3)`` (same frame as ``start``, already in metres -- the camera's
    centreline estimate has an unknown scale and must be rescaled first): an interpolating cubic
    spline (:func:`scipy.interpolate.make_interp_spline`, chord-length parameter, clamped end
    derivatives ``start_tangent`` and ``goal_direction``) through ``start`` and the centreline
    points ahead of it (those with a positive projection on ``start_tangent``), then cut at arc
    length ``length``, or extended straight along ``goal_direction`` when shorter.  Falls back
    to the Hermite path when no centreline point lies ahead.

    ``start_tangent`` and ``goal_direction`` are normalised (any non-zero vectors);
    ``length > 0`` metres; ``n >= 2``.  The path is C1 (continuous tangent) everywhere.
    """
    p0 = _as_vector(start, "start")
    t0 = _unit(_as_vector(start_tangent, "start_tangent", nonzero=True))
    g = _unit(_as_vector(goal_direction, "goal_direction", nonzero=True))
    L = check_range(length, "length", 0.0, lo_open=True)
    n = check_int(n, "n", 2)
    if centerline is not None:
        c = np.asarray(centerline, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 1:
            raise ValueError(f"centerline must have shape (k, 3) with k >= 1, got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("centerline contains NaN or inf")
        ahead = c[(c - p0) @ t0 > 0]
        knots = [p0]
        for q in ahead:
            if np.linalg.norm(q - knots[-1]) > 1e-9 * max(1.0, L):
                knots.append(q)
        if len(knots) >= 2:
            X = np.array(knots)
            tk = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
            spl = make_interp_spline(tk, X, k=3, bc_type=([(1, t0)], [(1, g)]))
            return _resample_arclength(spl, 0.0, tk[-1], n, length=L, extend=g)
    # unit-chord Hermite curve 0 -> g (tangents t0, g); the path is p0 + c * curve, arc length c * unit length
    herm = CubicHermiteSpline([0.0, 1.0], np.stack([np.zeros(3), g]), np.stack([t0, g]))
    unit = _resample_arclength(herm, 0.0, 1.0, n)
    unit_len = float(np.linalg.norm(np.diff(herm(np.linspace(0.0, 1.0, 4000)), axis=0), axis=1).sum())
    return p0 + (L / unit_len) * unit


def select_detection(detections: Iterable[Detection], K: Any, pose_rotation: Any, desired_direction_world: Any,
                     max_angle_deg: float | None = None) -> Detection | None:
    """The operator's choice: the detection whose bearing, rotated to the world by
    ``pose_rotation`` (3x3 world_from_camera, or an object with ``.rotation``), is closest in
    angle to ``desired_direction_world`` (3,) (e.g. toward the next branch of the route; any
    non-zero vector).  ``None`` when there is no detection, or when the best is more than
    ``max_angle_deg`` away (if given).  Ties go to the higher score.  Scale-free."""
    dets = list(detections)
    for i, d in enumerate(dets):
        if not isinstance(d, Detection):
            raise ValueError(f"detections[{i}] must be a Detection, got {type(d).__name__}")
    R = pose_rotation.rotation if hasattr(pose_rotation, "rotation") else pose_rotation
    try:
        R = np.asarray(R, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("pose_rotation must be a 3x3 rotation matrix") from None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"pose_rotation must be a finite 3x3 rotation matrix, got shape {R.shape}")
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ValueError("pose_rotation must be a rotation matrix (orthonormal, det +1)")
    want = _unit(_as_vector(desired_direction_world, "desired_direction_world", nonzero=True))
    if max_angle_deg is not None:
        max_angle_deg = check_range(max_angle_deg, "max_angle_deg", 0.0, 180.0)
    k = _intrinsics(K)
    if not dets:
        return None
    angles = [math.degrees(math.acos(float(np.clip(np.dot(R @ bearing(d, k), want), -1.0, 1.0)))) for d in dets]
    best = min(range(len(dets)), key=lambda i: (round(angles[i], 9), -dets[i].score))
    if max_angle_deg is not None and angles[best] > max_angle_deg:
        return None
    return dets[best]
