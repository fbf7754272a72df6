"""A trained lumen detector (e.g. a YOLO exported to ONNX) run with ``onnxruntime``, an optional
package imported only when a model is loaded, and the decoding of detector outputs."""

from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from ..._checks import check_range
from .detection import Detection, _as_image, _nms

__all__ = ["decode_detections", "OnnxLumenDetector"]


def decode_detections(
    output: ArrayLike,
    input_size: tuple[int, int],
    image_size: tuple[int, int],
    score_threshold: float = 0.25,
    output_format: str = "auto",
    nms_iou: float = 0.5,
    class_names: Sequence[str] = ("lumen",),
    max_detections: int = 100,
) -> list[Detection]:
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
    package's pixel convention (pixel centres at integer coordinates), clipped to the image;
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
        out.append(
            Detection(
                (u0, v0, u1, v1),
                float(np.clip(s, 0.0, 1.0)),
                ((u0 + u1) / 2, (v0 + v1) / 2),
                label,
                bool(u0 <= -0.5 or v0 <= -0.5 or u1 >= wim - 0.5 or v1 >= him - 0.5),
            )
        )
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

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        input_size: tuple[int, int] = (128, 128),
        score_threshold: float = 0.25,
        normalization: str = "minmax",
        channels: int = 1,
        output_format: str = "auto",
        nms_iou: float = 0.5,
        class_names: Sequence[str] = ("lumen",),
        providers: Sequence[str] | None = None,
        session: Any = None,
    ) -> None:  # an onnxruntime.InferenceSession (optional package)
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

    def preprocess(self, image: ArrayLike) -> np.ndarray:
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

    def detect(self, image: ArrayLike) -> list[Detection]:
        """Detections in ``image`` ``(H, W)``, boxes in image pixels, sorted by score."""
        x = _as_image(image, "image", positive=False)
        out = self.session.run(None, {self.input_name: self.preprocess(x)})[0]
        return decode_detections(
            out, self.input_size, x.shape, self.score_threshold, self.output_format, self.nms_iou, self.class_names
        )
