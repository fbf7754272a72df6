"""From a detection to directions and points: back-projection of a z-depth image, the deep points
of an opening, the visible centreline toward it and its direction, and the bearing of its
centre (scale-free where the docstrings say so; conventions: see :mod:`cwbc.broncho.lumen`)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import check_int, check_range
from .detection import Detection, HasIntrinsics, _as_image, _intrinsics, _unit

__all__ = ["back_project", "lumen_points", "estimate_centerline", "centerline_direction", "bearing"]


def _pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rays ``K^-1 [u, v, 1]`` with z = 1, shape ``u.shape + (3,)``."""
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    rays: np.ndarray = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays


def back_project(depth: ArrayLike, K: ArrayLike | HasIntrinsics) -> np.ndarray:
    """Camera-frame points ``(H, W, 3)`` of a z-depth image ``(H, W)``: pixel ``(u, v)`` with
    depth ``z`` -> ``z * K^-1 [u, v, 1]`` (so the point's z equals the depth).  Any depth scale
    carries over to the points."""
    d = _as_image(depth, "depth", positive=True)
    k = _intrinsics(K)
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    points: np.ndarray = _pixel_rays(k, u, v) * d[..., None]
    return points


def _check_detection(detection: object) -> Detection:
    if not isinstance(detection, Detection):
        raise ValueError(f"detection must be a Detection, got {type(detection).__name__}")
    return detection


def lumen_points(
    depth: ArrayLike, K: ArrayLike | HasIntrinsics, detection: Detection, quantile: float = 0.5
) -> np.ndarray:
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
    pts = back_project(d, K)[r0 : r1 + 1, c0 : c1 + 1].reshape(-1, 3)
    z = pts[:, 2]
    deep: np.ndarray = pts[z >= np.quantile(z, q)]
    return deep


def _area_weights(P: np.ndarray) -> np.ndarray:
    """Surface area seen by each pixel of a back-projected image ``P (H, W, 3)``: ``|dP/du x dP/dv|``,
    capped at 10x its median (occlusion edges)."""
    Pu = np.gradient(P, axis=1)
    Pv = np.gradient(P, axis=0)
    a = np.linalg.norm(np.cross(Pu, Pv), axis=-1)
    med = np.median(a)
    return np.minimum(a, 10.0 * med) if med > 0 else np.ones_like(a)


def estimate_centerline(
    depth: ArrayLike, K: ArrayLike | HasIntrinsics, detection: Detection, n_bins: int = 5, quantile: float = 0.5
) -> np.ndarray:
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
    pts = P[r0 : r1 + 1, c0 : c1 + 1].reshape(-1, 3)
    w = A[r0 : r1 + 1, c0 : c1 + 1].ravel()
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


def centerline_direction(centerline: ArrayLike) -> np.ndarray:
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
    d: np.ndarray = vt[0]
    return d if np.dot(d, c[-1] - c[0]) >= 0 else -d


def bearing(detection: Detection, K: ArrayLike | HasIntrinsics) -> np.ndarray:
    """Unit ray ``(3,)`` through the detection's centre pixel, camera frame (scale-free)."""
    det = _check_detection(detection)
    k = _intrinsics(K)
    return _unit(_pixel_rays(k, np.array(det.center[0]), np.array(det.center[1])))
