"""Tracking, shape and timing metrics of cwbc, and their aggregation across trials.

One module for sim, compare, hardware, replay and broncho, so a number means the same everywhere.

All inputs and outputs are SI (metres, seconds); reports convert to millimetres and say so.

Definitions (``e_k`` the tip error after the ``k``-th command, at time ``t_k``, ``k = 1..N``):

* ``rmse``  = sqrt(mean_k e_k^2), ``mean`` = mean_k e_k, ``max`` = max_k e_k over the whole run,
  the initial approach from the straight robot included (as the paper).
* ``ss_mean``, ``ss_max``: mean and max over the samples with ``t_k >= settle_window`` (steady
  state, after the approach).  The default window is :data:`DEFAULT_SETTLE_WINDOW`.
* settling time for a threshold ``h``: the earliest sample time ``t_j`` such that
  ``e_k <= h`` for every ``k >= j``; NaN when the final error is above ``h`` (never settled).
* shape error: the mean over backbone points of the pointwise distance to the reference shape.
* controller time per step: median and 95th percentile of the wall-clock time of ``step``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "DEFAULT_SETTLE_WINDOW",
    "DEFAULT_SETTLE_THRESHOLD",
    "tip_errors",
    "shape_errors",
    "tracking_metrics",
    "settling_time",
    "timing_metrics",
    "distribution",
    "aggregate",
]

#: Steady-state metrics use the samples at t >= this many seconds (s).
DEFAULT_SETTLE_WINDOW = 2.0
#: Settling-time threshold for the tip and the shape error in reaching (m).
DEFAULT_SETTLE_THRESHOLD = 2e-3


def _series(e: ArrayLike, name: str) -> np.ndarray:
    e = np.asarray(e, dtype=float)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError(f"{name} contains NaN or inf")
    return e


def tip_errors(tip: ArrayLike, tip_ref: ArrayLike) -> np.ndarray:
    """Euclidean tip error per step: tip (N, 3), tip_ref (N, 3) -> (N,) metres."""
    a = np.asarray(tip, dtype=float)
    b = np.asarray(tip_ref, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"tip and tip_ref must both have shape (N, 3), got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)


def shape_errors(backbone: ArrayLike, shape_ref: ArrayLike) -> np.ndarray:
    """Mean pointwise distance between backbones: backbone (N, m, 3), shape_ref (m, 3) or
    (N, m, 3) -> (N,) metres."""
    x = np.asarray(backbone, dtype=float)
    r = np.asarray(shape_ref, dtype=float)
    if x.ndim != 3 or x.shape[-1] != 3 or r.shape[-2:] != x.shape[-2:] or r.ndim not in (2, 3):
        raise ValueError(
            f"backbone must have shape (N, m, 3) and shape_ref (m, 3) or (N, m, 3), got {x.shape} and {r.shape}"
        )
    return np.linalg.norm(x - r, axis=-1).mean(axis=-1)


def tracking_metrics(t: ArrayLike, err: ArrayLike, settle_window: float = DEFAULT_SETTLE_WINDOW) -> dict[str, float]:
    """RMSE, mean, max over the run and steady-state mean, max after ``settle_window`` seconds.

    t : (N,) sample times (s), err : (N,) errors (m).  Steady-state values are NaN when no sample
    lies at or after the window.  Returns keys ``rmse, mean, max, ss_mean, ss_max`` (m).
    """
    t = _series(t, "t")
    e = _series(err, "err")
    if t.shape != e.shape:
        raise ValueError(f"t and err must have the same shape, got {t.shape} and {e.shape}")
    ss = e[t >= settle_window - 1e-12]
    return {
        "rmse": float(np.sqrt(np.mean(e * e))),
        "mean": float(e.mean()),
        "max": float(e.max()),
        "ss_mean": float(ss.mean()) if ss.size else math.nan,
        "ss_max": float(ss.max()) if ss.size else math.nan,
    }


def settling_time(t: ArrayLike, err: ArrayLike, threshold: float = DEFAULT_SETTLE_THRESHOLD) -> float:
    """Earliest ``t_j`` with ``err[k] <= threshold`` for all ``k >= j``; NaN if ``err[-1] > threshold``.

    t : (N,) s, err : (N,) m, threshold in m.
    """
    t = _series(t, "t")
    e = _series(err, "err")
    if t.shape != e.shape:
        raise ValueError(f"t and err must have the same shape, got {t.shape} and {e.shape}")
    if not (threshold > 0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a positive number of metres, got {threshold}")
    above = np.flatnonzero(e > threshold)
    if above.size == 0:
        return float(t[0])
    last = above[-1]
    return math.nan if last == e.size - 1 else float(t[last + 1])


def timing_metrics(step_times: ArrayLike) -> dict[str, float]:
    """Median and 95th percentile of controller times per step: (N,) s -> ``{median, p95}`` s."""
    s = _series(step_times, "step_times")
    return {"median": float(np.median(s)), "p95": float(np.percentile(s, 95))}


def distribution(x: ArrayLike, scale: float = 1.0) -> dict[str, float]:
    """``{n, median, p95, max}`` of a sample ``x (N,)`` (times, latencies), each times ``scale``
    (e.g. 1e3 for ms); ``{"n": 0}`` for an empty sample."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": float(np.median(a) * scale),
        "p95": float(np.percentile(a, 95) * scale),
        "max": float(a.max() * scale),
    }


def aggregate(records: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation (population, ddof=0) of every numeric key across trials.

    NaN values (e.g. a settling time that never settled) are left out of mean and std and
    counted: each key gets ``{"mean", "std", "n", "n_nan"}``.
    """
    recs = list(records)
    keys: list[str] = []
    for r in recs:
        for k, v in r.items():
            if k not in keys and isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
                keys.append(k)
    out: dict[str, dict[str, float]] = {}
    for k in keys:
        vals = np.array([float(r[k]) for r in recs if k in r], dtype=float)
        fin = vals[np.isfinite(vals)]
        out[k] = {
            "mean": float(fin.mean()) if fin.size else math.nan,
            "std": float(fin.std()) if fin.size else math.nan,
            "n": int(fin.size),
            "n_nan": int(vals.size - fin.size),
        }
    return out
