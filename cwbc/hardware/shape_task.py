"""Whole-body tasks on the robot: the shape reference file and the measured shape error.

A shape reference is one backbone to hold (CSV with header ``x,y,z``, metres, one row per
backbone point: base excluded, tip last, ``points_per_segment`` rows per segment, segments base
first).  :func:`load_shape_reference` refuses any other row count, a NaN and a point outside the
workspace, naming the row.  :func:`shape_error_stats` scores the measured backbones (the robot's
SHAPE frames) against it.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .. import metrics as M
from ..references import SampledReference
from ..robot import RobotSpec

__all__ = ["load_shape_reference", "hold_reference", "shape_error_stats", "reach_bound"]


def reach_bound(spec: RobotSpec, points_per_segment: int) -> np.ndarray:
    """Largest distance from the base of each backbone point ``(m,)`` (m): the arc length up to
    it with every segment at its longest extension (a point can be no farther than that)."""
    lmax = np.array([s.l0 + s.dl_limits[1] for s in spec.segments])
    start = np.concatenate([[0.0], np.cumsum(lmax)[:-1]])
    j = np.arange(1, points_per_segment + 1) / points_per_segment
    out: np.ndarray = (start[:, None] + lmax[:, None] * j[None, :]).reshape(-1)
    return out


def load_shape_reference(path: str | os.PathLike[str], spec: RobotSpec, points_per_segment: int) -> np.ndarray:
    """The backbone ``(n_segments * points_per_segment, 3)`` (m) of a shape reference CSV (see
    the module docstring); ValueError names the file, the row and what is wrong."""
    p = Path(path)
    m = spec.n_segments * int(points_per_segment)
    what = f"shape reference {p}"
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what}: cannot read it ({exc})") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows or [c.strip().lower() for c in rows[0]] != ["x", "y", "z"]:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise ValueError(f"{what}: the first line must be the header x,y,z (metres), got {got!r}")
    data = rows[1:]
    if len(data) != m:
        raise ValueError(
            f"{what}: {len(data)} point rows, but robot {spec.name!r} at {points_per_segment} points per "
            f"segment has {m} backbone points ({spec.n_segments} segments x {points_per_segment}; base "
            "excluded, tip last); write one row per point, or plan at another sampling with "
            "--controller-option points_per_segment=N"
        )
    pts = np.empty((m, 3))
    bound = reach_bound(spec, points_per_segment)
    for i, row in enumerate(data):
        line = i + 2  # the header is line 1
        if len(row) != 3:
            raise ValueError(f"{what}: row {i + 1} (line {line}) has {len(row)} fields, expected 3 (x,y,z)")
        try:
            v = [float(c) for c in row]
        except ValueError:
            raise ValueError(f"{what}: row {i + 1} (line {line}) is not three numbers: {','.join(row)!r}") from None
        if not all(math.isfinite(c) for c in v):
            raise ValueError(f"{what}: row {i + 1} (line {line}) holds NaN or inf: {','.join(row)!r}")
        r = math.sqrt(sum(c * c for c in v))
        if r > bound[i] + 1e-9:
            raise ValueError(
                f"{what}: row {i + 1} (line {line}) = ({v[0]:.4g}, {v[1]:.4g}, {v[2]:.4g}) m lies {r:.4g} m from "
                f"the base, outside the workspace: backbone point {i + 1} of robot {spec.name!r} is at most "
                f"{bound[i]:.4g} m away (its arc length at full extension); are the units metres?"
            )
        pts[i] = v
    return pts


def hold_reference(point: np.ndarray, duration: float) -> SampledReference:
    """A tip reference that holds ``point (3,)`` for ``duration`` s (the tip of a shape reference
    when no tip trajectory is given)."""
    p = np.asarray(point, dtype=float).reshape(3)
    return SampledReference(times=np.array([0.0, float(duration)]), points=np.stack([p, p]), name="shape-tip")


def shape_error_stats(t: np.ndarray, errors: np.ndarray, settle_s: float) -> dict[str, Any]:
    """Mean backbone error of each measured shape ``errors (S,)`` (m, the mean over its points of
    the distance to the shape reference) at times ``t (S,)`` (s): run-wide mean and max, the
    steady-state mean (``t >= settle_s``, where samples lie there) and the final value, in mm."""
    e = np.asarray(errors, dtype=float)
    if e.size == 0:
        return {}
    tm = M.tracking_metrics(np.asarray(t, dtype=float), e, settle_s)
    out: dict[str, Any] = {
        "shape_err_mean_mm": tm["mean"] * 1e3,
        "shape_err_max_mm": tm["max"] * 1e3,
        "shape_err_final_mm": float(e[-1]) * 1e3,
    }
    if math.isfinite(tm["ss_mean"]):
        out["shape_err_ss_mean_mm"] = tm["ss_mean"] * 1e3
    return out
