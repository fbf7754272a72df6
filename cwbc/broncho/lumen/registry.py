"""Lumen detectors by name (:func:`make_detector`)."""

from __future__ import annotations

import inspect
from dataclasses import fields
from typing import Any

from .classical import ClassicalLumenDetector
from .detection import LumenDetector
from .onnx_detector import OnnxLumenDetector

__all__ = ["make_detector"]


_KINDS: dict[str, type[LumenDetector]] = {"classical": ClassicalLumenDetector, "onnx": OnnxLumenDetector}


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
