"""What a lumen detector returns (:class:`Detection`), what it is (:class:`LumenDetector`), the
non-maximum suppression both detectors use, and the input checks of the package (pixel and
camera conventions: see :mod:`cwbc.broncho.lumen`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import check_range

__all__ = ["Detection", "LumenDetector"]

_MIN_SIDE = 4  # smallest accepted image side, pixels


def _as_image(image: ArrayLike, name: str, positive: bool) -> np.ndarray:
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


def _as_vector(v: ArrayLike, name: str, n: int = 3, nonzero: bool = False) -> np.ndarray:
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
    u: np.ndarray = v / np.linalg.norm(v)
    return u


class HasIntrinsics(Protocol):
    """A camera: anything with a 3x3 intrinsic matrix ``K`` (e.g. :class:`cwbc.broncho.camera.PinholeCamera`)."""

    @property
    def K(self) -> np.ndarray: ...


def _intrinsics(K: ArrayLike | HasIntrinsics) -> np.ndarray:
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


@dataclass(frozen=True)
class Detection:
    """One lumen opening seen in an image.

    ``box`` ``(u0, v0, u1, v1)`` pixels (``u0 < u1``, ``v0 < v1``; see the package's pixel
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
