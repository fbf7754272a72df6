"""Paired comparison of two sides of a sweep, trial by trial.

The two sides are the two ``[compare]`` arms of one sweep (:func:`sides_from_arms`), or two sweep
folders (:func:`sides_from_dirs`: e.g. the same spec run before and after a change of the code).
Trials pair when they have the same grid coordinates (seed, scenario or phantom, plant, settings,
and for two folders the same arm) and the same trial id (index or target): the same random
streams under both sides, so the difference is the change alone.

Two bronchoscopy result folders pair the same way (:func:`sides_from_navigation`): a ``cwbc broncho
navigate`` folder (its ``summary.json``) or a ``cwbc broncho study`` folder (every run folder in
it), trial by trial on (run, target, ensemble copy), e.g. the same study command on two machines
or two commits.

Per scored metric (:data:`cwbc.sweep.tables.METRICS`), with ``d = b - a`` for every pair:

* **wins / losses / ties** of side ``b`` against side ``a``: a win is a pair where ``b`` is better
  by more than the metric's tie tolerance in the metric's direction (lower is better for errors,
  times and contacts, higher for clearance and success), a tie a pair with ``|d| <= tolerance``;
* **a paired test** computed by scipy: the Wilcoxon signed-rank test
  (``scipy.stats.wilcoxon(d, zero_method="wilcox")``, with the ties set to zero and so dropped),
  and for a success flag the sign test (the exact binomial test ``scipy.stats.binomtest(wins,
  wins + losses, 0.5)``).  When every pair is a tie there is nothing to test: ``p`` is None and
  ``note`` says so.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from ..broncho.navigation.table import run_folder
from ..io import write_json_atomic, write_text_atomic
from .store import load_trials, read_plan
from .tables import METRICS, Metric, metric_values

__all__ = [
    "compare_pairs",
    "sides_from_arms",
    "sides_from_dirs",
    "sides_from_navigation",
    "paired_comparison",
    "compare_dirs",
    "write_paired",
    "paired_markdown",
]

Side = dict[str, dict[str, Any]]


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def _varying(*plans: Mapping[str, Any]) -> set[str]:
    """The grid axes with more than one value in any of ``plans``, the seed left out."""
    return {a for p in plans for a, v in p.get("axes", {}).items() if len(v) > 1 and a != "seed"}


def _setup_label(coords: Mapping[str, Any], arm: str | None, varying: set[str]) -> str:
    """The set-up of a pair: its coordinates that vary in the grid, the seed left out (the seed is
    a replicate)."""
    parts = [f"{k}={v}" for k, v in coords.items() if k in varying]
    if arm is not None:
        parts.append(f"arm={arm}")
    return ", ".join(parts) or "all"


def _side(
    cells: Sequence[Mapping[str, Any]], trials: Mapping[str, Mapping[str, Any]], with_arm: bool, varying: set[str]
) -> Side:
    side: Side = {}
    for c in cells:
        arm = c["arm"] if with_arm else None
        for t, k in zip(c["trials"], c["trial_keys"], strict=True):
            if k in trials:
                pid = _canonical({"coords": c["coords"], "arm": arm, "trial": t})
                side[pid] = {
                    "setup": _setup_label(c["coords"], arm, varying),
                    "trial": t,
                    "key": k,
                    "record": trials[k],
                }
    return side


def sides_from_arms(
    plan: Mapping[str, Any], trials: Mapping[str, Mapping[str, Any]], arms: tuple[str, str] = ("a", "b")
) -> tuple[Side, Side]:
    """The two ``[compare]`` arms of one sweep (its ``sweep.json`` plan and stored trials)."""
    v = _varying(plan)
    a = _side([c for c in plan["cells"] if c["arm"] == arms[0]], trials, False, v)
    b = _side([c for c in plan["cells"] if c["arm"] == arms[1]], trials, False, v)
    return a, b


def sides_from_dirs(
    plan_a: Mapping[str, Any],
    trials_a: Mapping[str, Mapping[str, Any]],
    plan_b: Mapping[str, Any],
    trials_b: Mapping[str, Mapping[str, Any]],
) -> tuple[Side, Side]:
    """Two sweep folders, paired on (coordinates, arm, trial)."""
    if plan_a["kind"] != plan_b["kind"]:
        raise ValueError(f"cannot pair a {plan_a['kind']} sweep with a {plan_b['kind']} sweep")
    v = _varying(plan_a, plan_b)
    return _side(plan_a["cells"], trials_a, True, v), _side(plan_b["cells"], trials_b, True, v)


def _navigation_summaries(d: Path) -> list[tuple[Path, dict[str, Any]]]:
    """The ``summary.json`` of a navigate folder, or of every run folder of a study folder."""
    if (d / "summary.json").exists():
        paths = [d / "summary.json"]
    elif (d / "study.json").exists():
        paths = sorted(p / "summary.json" for p in d.iterdir() if (p / "summary.json").is_file())
    else:
        raise ValueError(
            f"{d} is neither a sweep folder (sweep.json), a `cwbc broncho navigate` folder (summary.json) nor a "
            "`cwbc broncho study` folder (study.json)"
        )
    out = []
    for p in paths:
        try:
            s = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}: not a readable navigation summary ({exc})") from None
        if not isinstance(s, dict) or s.get("format") != "cwbc-navigation":
            raise ValueError(f"{p}: not a cwbc navigation summary (format 'cwbc-navigation')")
        out.append((p, s))
    if not out:
        raise ValueError(f"{d}: a study folder without run folders (no */summary.json)")
    return out


def _provenance_line(s: Mapping[str, Any]) -> str:
    """Commit, BLAS kernels and numpy SIMD level of a run: what tells two machines apart."""
    prov = s.get("provenance", {})
    mach = prov.get("machine", {})
    commit = str(prov.get("git_commit") or "?")[:7] + (" (dirty)" if prov.get("git_dirty") else "")
    blas = sorted({str(b.get("architecture")) for b in mach.get("blas", [])}) or ["?"]
    simd = mach.get("numpy_simd", {})
    levels = [*simd.get("baseline", [])[-1:], *simd.get("dispatched", [])[-1:]]
    return (
        f"commit {commit}, {mach.get('cpu', '?')}, BLAS kernels {'/'.join(blas)}, numpy SIMD {'+'.join(levels) or '?'}"
    )


def sides_from_navigation(dir_: str | os.PathLike[str]) -> tuple[Side, str]:
    """The trials of a navigate or study folder, keyed on (run, target, copy), and a line naming
    the code and machine that made them (from the runs' provenance).  Every ensemble copy is a
    trial (copy 0 alone without ``--ensemble``)."""
    side: Side = {}
    lines = set()
    for _, s in _navigation_summaries(Path(dir_)):
        run = run_folder(str(s.get("mode")), str(s.get("task")))
        lines.add(_provenance_line(s))
        for rec in s.get("copies") or s.get("targets", []):
            copy = int(rec.get("copy", 0))
            pid = _canonical({"run": run, "target": rec["name"], "copy": copy})
            side[pid] = {
                "setup": run,
                "trial": rec["name"],
                "key": f"{run}/{rec['name']}#{copy}",
                "record": {"metrics": rec},
            }
    return side, "; ".join(sorted(lines))


def compare_pairs(a: Sequence[float], b: Sequence[float], metric: Metric, tolerance: float) -> dict[str, Any]:
    """Wins, losses and ties of ``b`` against ``a`` (paired, same order) and the paired test."""
    av, bv = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = bv - av
    n = int(d.size)
    if metric.direction == "higher":
        wins, losses = int(np.sum(d > tolerance)), int(np.sum(d < -tolerance))
    else:
        wins, losses = int(np.sum(d < -tolerance)), int(np.sum(d > tolerance))
    out: dict[str, Any] = {
        "direction": metric.direction,
        "tolerance": float(tolerance),
        "pairs": n,
        "wins": wins,
        "losses": losses,
        "ties": n - wins - losses,
        "mean_a": float(av.mean()) if n else None,
        "mean_b": float(bv.mean()) if n else None,
        "mean_diff": float(d.mean()) if n else None,
        "median_diff": float(np.median(d)) if n else None,
        "test": None,
        "statistic": None,
        "p": None,
        "note": "",
    }
    if n == 0:
        out["note"] = "no pairs with a value on both sides"
    elif wins + losses == 0:
        out["note"] = "every pair is a tie within the tolerance: nothing to test"
    elif metric.boolean:
        r = stats.binomtest(wins, wins + losses, 0.5)
        out.update(test="sign test (scipy.stats.binomtest, exact, two-sided)", statistic=float(wins), p=float(r.pvalue))
    else:
        dz = np.where(np.abs(d) <= tolerance, 0.0, d)
        r = stats.wilcoxon(dz, zero_method="wilcox")
        out.update(
            test="Wilcoxon signed-rank (scipy.stats.wilcoxon, zero_method='wilcox', two-sided; ties dropped)",
            statistic=float(r.statistic),
            p=float(r.pvalue),
        )
    return out


def _scored(kind: str, side_a: Side, side_b: Side) -> list[Metric]:
    present = set()
    for side in (side_a, side_b):
        for e in side.values():
            present |= set(e["record"].get("metrics", {}))
    return [m for m in METRICS.get(kind, []) if m.direction is not None and m.name in present]


def _values(
    kind: str, m: Metric, side_a: Side, side_b: Side, ids: Sequence[str]
) -> tuple[list[float], list[float], int]:
    a, b, skipped = [], [], 0
    for pid in ids:
        va = metric_values(kind, m.name, side_a[pid]["record"])
        vb = metric_values(kind, m.name, side_b[pid]["record"])
        if va is None and vb is None:
            continue  # the metric does not apply to this set-up (no obstacles, nothing reached)
        if va is None or vb is None:
            skipped += 1
            continue
        a.append(va)
        b.append(vb)
    return a, b, skipped


def paired_comparison(
    side_a: Side,
    side_b: Side,
    kind: str,
    tolerances: Mapping[str, float] | None = None,
    names: tuple[str, str] = ("a", "b"),
    descriptions: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Pair the two sides and compare them per metric, over all pairs and per set-up.

    tolerances : tie tolerance per metric (SI), replacing the registry's; names : what the
    sides are called (arms or folders); descriptions : what each side is (its settings).
    ``pairs_skipped`` counts the pairs where exactly one side has no value (e.g. time when a target was
    not reached on one side, a settling time that never settled)."""
    tol = {**{m.name: m.tolerance for m in METRICS.get(kind, [])}, **(tolerances or {})}
    common = sorted(set(side_a) & set(side_b))
    setups = sorted({side_a[p]["setup"] for p in common})
    res: dict[str, Any] = {
        "format": "cwbc-sweep-paired",
        "kind": kind,
        "a": names[0],
        "b": names[1],
        "descriptions": dict(descriptions or {}),
        "wins_mean": f"{names[1]} better than {names[0]}",
        "pairs": len(common),
        "only_a": len(set(side_a) - set(side_b)),
        "only_b": len(set(side_b) - set(side_a)),
        "metrics": {},
        "by_setup": {},
    }
    for m in _scored(kind, side_a, side_b):
        t = tol.get(m.name, 0.0)
        a, b, skipped = _values(kind, m, side_a, side_b, common)
        if not a and not skipped:
            continue  # no trial of either side has it (e.g. steady-state errors of runs shorter than the window)
        res["metrics"][m.name] = {**compare_pairs(a, b, m, t), "pairs_skipped": skipped, "where": m.where}
        for s in setups:
            ids = [p for p in common if side_a[p]["setup"] == s]
            a, b, skipped = _values(kind, m, side_a, side_b, ids)
            row = {**compare_pairs(a, b, m, t), "pairs_skipped": skipped}
            res["by_setup"].setdefault(s, {})[m.name] = row
    return res


def _p(p: float | None) -> str:
    return "-" if p is None else f"{p:.3g}"


def paired_markdown(res: Mapping[str, Any]) -> str:
    """The comparison as Markdown: one row per metric over every pair, then wins/losses/ties per set-up."""
    a, b = res["a"], res["b"]
    lines = [f"## Paired comparison: {b} vs {a} ({res['pairs']} pairs of trials)", ""]
    for side in (a, b):
        if side in res["descriptions"]:
            lines.append(f"- {side}: {res['descriptions'][side]}")
    if res["only_a"] or res["only_b"]:
        lines.append(f"- unpaired trials: {res['only_a']} only in {a}, {res['only_b']} only in {b}")
    lines += [
        f"- wins / losses / ties: of {b} against {a}, pair by pair, beyond the tie tolerance in the metric's direction",
        "- p: Wilcoxon signed-rank on the paired differences (ties dropped); sign test (exact binomial) for success flags",
        "",
        f"| metric | better | tie tol. | pairs | wins | losses | ties | mean {a} | mean {b} | median diff ({b} - {a}) | p |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in res["metrics"].items():
        sc, unit = (1e3, " mm") if name.endswith("_m") else (1.0, "")

        def f(v: float | None, sc: float = sc) -> str:
            return "-" if v is None else f"{v * sc:.4g}"

        n = str(r["pairs"]) + (f" (+{r['pairs_skipped']} skipped)" if r["pairs_skipped"] else "")
        lines.append(
            f"| {name}{unit and ' (mm)'} | {r['direction']} | {f(r['tolerance'])} | {n} | {r['wins']} | {r['losses']} | "
            f"{r['ties']} | {f(r['mean_a'])} | {f(r['mean_b'])} | {f(r['median_diff'])} | {_p(r['p'])} |"
        )
    notes = [f"- {name}: {r['note']}" for name, r in res["metrics"].items() if r["note"]]
    if notes:
        lines += ["", *notes]
    if res["by_setup"]:
        names = list(res["metrics"])
        lines += ["", f"### Per set-up: wins/losses/ties of {b} (p)", ""]
        lines.append("| set-up | " + " | ".join(names) + " |")
        lines.append("|---|" + "---|" * len(names))
        for s, row in res["by_setup"].items():
            cells = [
                f"{row[n]['wins']}/{row[n]['losses']}/{row[n]['ties']} ({_p(row[n]['p'])})" if row[n]["pairs"] else "-"
                for n in names
            ]
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_paired(out: str | os.PathLike[str], res: Mapping[str, Any]) -> list[Path]:
    """``DIR/paired.json`` and ``DIR/paired.md``."""
    out = Path(out)
    write_json_atomic(out / "paired.json", res)
    write_text_atomic(out / "paired.md", paired_markdown(res))
    return [out / "paired.json", out / "paired.md"]


def compare_dirs(
    dir_a: str | os.PathLike[str], dir_b: str | os.PathLike[str], tolerances: Mapping[str, float] | None = None
) -> dict[str, Any]:
    """Pair two sweep folders, or two bronchoscopy navigate / study folders, trial by trial (see the
    module docstring); tolerances default to the registry's, then (sweeps) to ``[compare]
    tolerance`` of the second folder's spec."""
    sweeps = [(Path(d) / "sweep.json").exists() for d in (dir_a, dir_b)]
    if not any(sweeps):
        (side_a, desc_a), (side_b, desc_b) = sides_from_navigation(dir_a), sides_from_navigation(dir_b)
        if not set(side_a) & set(side_b):
            raise ValueError(f"{dir_a} and {dir_b} have no trials in common (the same runs, targets and copies)")
        names = (str(dir_a), str(dir_b))
        return paired_comparison(side_a, side_b, "broncho", tolerances, names, dict(zip(names, (desc_a, desc_b))))
    if not all(sweeps):
        other = Path(dir_b if sweeps[0] else dir_a)
        if (other / "summary.json").exists() or (other / "study.json").exists():
            raise ValueError(f"cannot pair a sweep folder with a navigation folder ({dir_a}, {dir_b})")
        read_plan(other)  # the clear error of a folder that is no sweep either
    plans, trials = [], []
    for d in (dir_a, dir_b):
        plan = read_plan(d)
        plans.append(plan)
        trials.append(load_trials(d, sorted({k for c in plan["cells"] for k in c["trial_keys"]})))
    side_a, side_b = sides_from_dirs(plans[0], trials[0], plans[1], trials[1])
    if not set(side_a) & set(side_b):
        raise ValueError(
            f"{dir_a} and {dir_b} have no trials in common (pairs need the same grid coordinates and trial ids)"
        )
    tol = {**plans[1].get("tolerances", {}), **(tolerances or {})}
    return paired_comparison(side_a, side_b, plans[0]["kind"], tol, (str(dir_a), str(dir_b)))
