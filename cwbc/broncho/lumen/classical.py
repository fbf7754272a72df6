"""The classical lumen detector: the deep regions of a scale-free depth estimate, found over a
hierarchy of depth thresholds (no training, no data)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from ..._checks import bounded, validate_fields
from .detection import Detection, _as_image, _nms

__all__ = ["ClassicalLumenDetector"]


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

    min_ratio: float = bounded(1.6, gt=1)
    n_levels: int = bounded(16, ge=2, integer=True)
    top_fraction: float = bounded(0.9, gt=0, le=1)
    min_area: float = bounded(0.002, gt=0, le=1)
    min_prominence: float = bounded(1.15, ge=1, le=100)
    area_half: float = bounded(0.02, gt=0, le=1)
    smooth_sigma: float = bounded(1.0, ge=0, le=20)
    border_penalty: float = bounded(0.5, ge=0, le=1)
    min_score: float = bounded(0.1, ge=0, le=1)
    nms_iou: float = bounded(0.5, ge=0, le=1)
    max_detections: int = bounded(6, ge=1, integer=True)

    def __post_init__(self) -> None:
        validate_fields(self, "ClassicalLumenDetector.")

    def levels(self, r_max: float) -> np.ndarray:
        """The normalised-depth thresholds for a frame whose deepest normalised value is ``r_max``."""
        lo = self.min_ratio
        hi = max(lo, lo * (r_max / lo) ** self.top_fraction)
        thresholds: np.ndarray = lo * (hi / lo) ** np.linspace(0.0, 1.0, self.n_levels)
        return thresholds

    def detect(self, image: ArrayLike) -> list[Detection]:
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
