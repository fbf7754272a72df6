"""The tables of a sweep: one per metric, one row per cell (its coordinates, the mean and spread
over its trials, the counts), written as JSON, CSV and Markdown.

Also the metric registry the tables and the paired comparison share: which way is better and
the tie tolerance of each metric (:data:`METRICS`).  Metrics are in SI units in JSON and CSV;
the Markdown prints lengths in millimetres and says so in its headings.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_json_atomic, write_text_atomic

__all__ = ["Metric", "METRICS", "metric_info", "metric_values", "build_tables", "write_tables", "tables_markdown"]


@dataclass(frozen=True)
class Metric:
    """How a metric is read: ``direction`` "lower" or "higher" is better (None: not a score, shown
    in the tables only); ``tolerance``: differences up to this are ties in a paired comparison (SI
    units); ``boolean``: a success flag (counts and rate, sign test); ``where``: counted only on
    the trials where that boolean metric is true (the broncho time: reached targets only)."""

    name: str
    direction: str | None
    tolerance: float = 0.0
    boolean: bool = False
    where: str | None = None
    description: str = ""


_L = 1e-5  # 10 micrometres: below what the metrics resolve (FBG shape sensing is 0.2-0.5 mm)

METRICS: dict[str, list[Metric]] = {
    "simulate": [
        Metric("tip_rmse_m", "lower", _L, description="tip RMSE over the run, approach included"),
        Metric("tip_mean_m", "lower", _L, description="mean tip error over the run"),
        Metric("tip_max_m", "lower", _L, description="largest tip error"),
        Metric("tip_ss_mean_m", "lower", _L, description="mean tip error after the settle window"),
        Metric("tip_ss_max_m", "lower", _L, description="largest tip error after the settle window"),
        Metric("final_tip_error_m", "lower", _L, description="tip error at the end (reaching, teleop)"),
        Metric("final_shape_error_m", "lower", _L, description="shape error at the end"),
        Metric("shape_mean_m", "lower", _L, description="mean shape error over the run"),
        Metric("settling_time_tip_s", "lower", 1e-9, description="tip settling time (missing: never settled)"),
        Metric("settling_time_shape_s", "lower", 1e-9, description="shape settling time (missing: never settled)"),
        Metric("min_clearance_m", "higher", _L, description="smallest backbone-obstacle distance"),
        Metric("clearance_violations", "lower", 0.0, description="steps below the required clearance"),
        Metric("step_time_median_s", "lower", 1e-4, description="median controller step time (machine-dependent)"),
        Metric("step_time_p95_s", None, description="95th percentile of the step time"),
        Metric("unreachable_points", None, description="reference samples outside the workspace"),
    ],
    "broncho": [
        Metric("reached", "higher", boolean=True, description="target reached within the time limit"),
        Metric("contact_episodes", "lower", 0.0, description="contact episodes per trial (1 s clear ends one)"),
        Metric("wall_contacts", "lower", 0.0, description="wall contacts per trial (rising edges, 0.5 mm release)"),
        Metric("max_penetration_m", "lower", _L, description="deepest penetration into the wall"),
        Metric("time_s", "lower", 1e-6, where="reached", description="time to the target"),
        Metric("min_clearance_m", "higher", _L, description="smallest body-wall clearance"),
        Metric("final_tip_error_m", "lower", _L, description="tip distance to the target at the end"),
        Metric("path_length_m", None, description="tip path length"),
        Metric("steps", None, description="control steps"),
        Metric(
            "reregistration.error_m",
            "lower",
            _L,
            description="camera re-registration: the estimate's distance from the roadmap's true offset at the final tip",
        ),
    ],
}

_SKIP = {"wall_time_s"}  # wall-clock time of a trial: machine load, not a result


def metric_info(kind: str, name: str) -> Metric:
    """The registry entry of ``name`` (a table-only entry for a metric it does not list)."""
    for m in METRICS.get(kind, []):
        if m.name == name:
            return m
    return Metric(name, None)


def _number(v: Any) -> float | None:
    if v is None or isinstance(v, (str, list, dict)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def metric_values(kind: str, name: str, rec: Mapping[str, Any]) -> float | None:
    """The value of metric ``name`` in a stored trial (booleans as 0/1); None when missing, not
    finite, or outside the metric's ``where`` condition."""
    m = metric_info(kind, name)
    metrics = rec.get("metrics", {})
    if m.where is not None and not metrics.get(m.where):
        return None
    v = _lookup(metrics, name)
    if isinstance(v, bool):
        return float(v)
    return _number(v)


def _lookup(metrics: Mapping[str, Any], name: str) -> Any:
    """``metrics[name]``, or for a dotted name of the registry (``"reregistration.error_m"``)
    the entry inside the record's nested dict; None when absent."""
    v: Any = metrics.get(name)
    if v is None and "." in name:
        head, _, rest = name.partition(".")
        inner = metrics.get(head)
        v = inner.get(rest) if isinstance(inner, Mapping) else None
    return v


def _metric_names(kind: str, records: Sequence[Mapping[str, Any]]) -> list[str]:
    seen: list[str] = []
    nested = [m.name for m in METRICS.get(kind, []) if "." in m.name]
    for r in records:
        metrics = r.get("metrics", {})
        for k, v in metrics.items():
            if k not in seen and k not in _SKIP and (isinstance(v, (bool, int, float)) or v is None):
                seen.append(k)
        for k in nested:
            if k not in seen and isinstance(_lookup(metrics, k), (int, float)):
                seen.append(k)
    order = [m.name for m in METRICS.get(kind, [])]
    return [n for n in order if n in seen] + [n for n in seen if n not in order]


def _stats(values: Sequence[float | None], boolean: bool) -> dict[str, Any]:
    ok = np.array([v for v in values if v is not None], dtype=float)
    row: dict[str, Any] = {"n": int(ok.size), "n_missing": len(values) - int(ok.size)}
    if boolean:
        row["count"] = int(ok.sum())
        row["rate"] = float(ok.mean()) if ok.size else None
        return row
    row["mean"] = float(ok.mean()) if ok.size else None
    row["std"] = float(ok.std(ddof=1)) if ok.size > 1 else None
    row["min"] = float(ok.min()) if ok.size else None
    row["max"] = float(ok.max()) if ok.size else None
    row["median"] = float(np.median(ok)) if ok.size else None
    return row


def build_tables(plan: Mapping[str, Any], trials: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """One table per metric from a sweep plan (``sweep.json``) and its stored trials (by key).

    Each row is a cell: ``coords``, ``arm``, ``settings`` (every dotted override), ``setup_key``, ``trials`` (planned), ``stored``, and
    ``n`` (trials with a value), ``n_missing``, then ``mean``, ``std`` (sample, n-1; None below
    two values), ``min``, ``max``, ``median`` -- or ``count`` and ``rate`` for a success flag."""
    kind = plan["kind"]
    cells = plan["cells"]
    per_cell = [[trials[k] for k in c["trial_keys"] if k in trials] for c in cells]
    names = _metric_names(kind, [r for rs in per_cell for r in rs])
    varying = [a for a, vals in plan["axes"].items() if len(vals) > 1]
    out: dict[str, Any] = {"kind": kind, "varying": varying, "compare": plan.get("compare") is not None, "metrics": {}}
    for name in names:
        m = metric_info(kind, name)
        rows = []
        for c, recs in zip(cells, per_cell, strict=True):
            vals = [metric_values(kind, name, r) for r in recs]
            rows.append(
                {
                    "cell": c["index"],
                    "coords": c["coords"],
                    "arm": c["arm"],
                    "settings": c["settings"],
                    "setup_key": c["setup_key"],
                    "trials": len(c["trial_keys"]),
                    "stored": len(recs),
                    **_stats(vals, m.boolean),
                }
            )
        out["metrics"][name] = {
            "direction": m.direction,
            "boolean": m.boolean,
            "where": m.where,
            "description": m.description,
            "rows": rows,
        }
    return out


def _scale(name: str) -> tuple[float, str]:
    return (1e3, "mm") if name.endswith("_m") else (1.0, "s" if name.endswith("_s") else "")


def _fmt(v: float | None, scale: float) -> str:
    return "-" if v is None else f"{v * scale:.4g}"


def _coord_cells(row: Mapping[str, Any], varying: Sequence[str], compare: bool) -> list[str]:
    cells = [str(row["cell"]), *(str(row["coords"].get(a)) for a in varying)]
    return cells + ([str(row["arm"])] if compare else [])


def tables_markdown(tables: Mapping[str, Any]) -> str:
    """All tables as Markdown, one section per metric (lengths in mm)."""
    varying, compare = tables["varying"], tables["compare"]
    lines: list[str] = []
    for name, t in tables["metrics"].items():
        scale, unit = _scale(name)
        better = {"lower": "lower is better", "higher": "higher is better"}.get(t["direction"] or "", "not scored")
        where = f", {t['where']} trials only" if t["where"] else ""
        lines += [
            f"### {name}" + (f" ({unit})" if unit else "") + f": {t['description'] or name} ({better}{where})",
            "",
        ]
        head = ["cell", *varying, *(["arm"] if compare else [])]
        if t["boolean"]:
            cols = ["trials", "count", "rate"]
        else:
            cols = ["n", "mean", "std", "min", "max", "missing"]
        lines.append("| " + " | ".join(head + cols) + " |")
        lines.append("|" + "---|" * (len(head) + len(cols)))
        for r in t["rows"]:
            if t["boolean"]:
                vals = [str(r["n"]), str(r["count"]), "-" if r["rate"] is None else f"{r['rate']:.2f}"]
            else:
                vals = [
                    str(r["n"]),
                    _fmt(r["mean"], scale),
                    _fmt(r["std"], scale),
                    _fmt(r["min"], scale),
                    _fmt(r["max"], scale),
                    str(r["n_missing"]),
                ]
            lines.append("| " + " | ".join(_coord_cells(r, varying, compare) + vals) + " |")
        lines.append("")
    return "\n".join(lines)


def _csv(name: str, t: Mapping[str, Any], axes: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    stats = (
        ["n", "n_missing", "count", "rate"]
        if t["boolean"]
        else ["n", "n_missing", "mean", "std", "min", "max", "median"]
    )
    w.writerow(["cell", *axes, "arm", "setup_key", "trials", "stored", *stats])
    for r in t["rows"]:
        w.writerow(
            [r["cell"], *(r["coords"].get(a) for a in axes), r["arm"] or "", r["setup_key"], r["trials"], r["stored"]]
            + ["" if r[s] is None else r[s] for s in stats]
        )
    return buf.getvalue()


def write_tables(out: str | os.PathLike[str], tables: Mapping[str, Any]) -> list[Path]:
    """``DIR/tables.json``, ``DIR/tables.md`` and ``DIR/tables/<metric>.csv`` (SI units)."""
    out = Path(out)
    paths = [out / "tables.json", out / "tables.md"]
    write_json_atomic(paths[0], tables)
    write_text_atomic(paths[1], tables_markdown(tables))
    for name, t in tables["metrics"].items():
        axes = list(t["rows"][0]["coords"]) if t["rows"] else []
        p = out / "tables" / f"{name}.csv"
        write_text_atomic(p, _csv(name, t, axes))
        paths.append(p)
    return paths
