"""Input validation shared by the geometry classes: clear errors naming the field and the
accepted shape or range, never a traceback from deep inside numpy."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._checks import check_finite, check_range, float_array


def vec3(value: ArrayLike, name: str) -> np.ndarray:
    """``value`` as a read-only float array of shape (3,) (metres), finite."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (x, y, z) in metres, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (x, y, z in metres), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def radius(value: object, name: str) -> float:
    """``value`` as a finite float >= 0 (metres)."""
    return check_range(value, name, 0.0, unit="m")


def check_points(points: ArrayLike, name: str, min_ndim: int = 2) -> np.ndarray:
    """``points`` as a finite float array of shape ``(..., m, 3)`` (``(..., 3)`` with ``min_ndim=1``)."""
    p = float_array(points, name, "an array of numbers with shape (..., 3)")
    if p.ndim < min_ndim or p.shape[-1] != 3:
        want = "(..., m, 3)" if min_ndim >= 2 else "(..., 3)"
        raise ValueError(f"{name} must have shape {want} (metres), got shape {p.shape}")
    return check_finite(p, name)


def positions(value: ArrayLike, name: str) -> np.ndarray:
    """Obstacle positions ``(*B, k, 3)`` as a finite float array."""
    arr = float_array(value, name, "an array of numbers with shape (*B, k, 3)", copy=True)
    if arr.ndim < 2 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (*B, k, 3) (metres; B = () or (T,)), got shape {arr.shape}")
    return check_finite(arr, name)


def radii(value: ArrayLike, k: int, name: str) -> np.ndarray:
    """One radius per obstacle, ``(k,)`` (a scalar is repeated), finite and >= 0 (metres)."""
    arr = float_array(value, name, f"{k} numbers (metres)", copy=True)
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise ValueError(f"{name} must have shape ({k},) (one radius per obstacle), got shape {arr.shape}")
    check_finite(arr, name)
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0 m, got {arr.tolist()}")
    return arr


def frozen(arr: np.ndarray) -> np.ndarray:
    """A read-only, C-contiguous float copy (or view) of ``arr``."""
    arr = np.ascontiguousarray(arr, dtype=float)
    arr.setflags(write=False)
    return arr


def unit(v: np.ndarray) -> np.ndarray:
    """``v (..., 3)`` divided by its length; zero where the length is zero (the direction is
    undefined there: a point on a sphere's centre or a capsule's axis)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)
