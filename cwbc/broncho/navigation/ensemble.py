"""Ensembles of perturbed copies of a navigation trial, and the spread of their outcomes.

A trial is deterministic on one machine, but a trial that runs for a minute along the safety
filter's 0.5 mm margin is chaotic: another rounding in one floating-point operation (another
BLAS kernel, another CPU, another order of a reduction) can decide whether it reaches its target.
One deterministic run per target does not say how far its numbers carry to another machine.

An ensemble runs every target as ``n`` copies.  Copy 0 is the plain trial, bit for bit.  Copy
``j > 0`` is the same trial (the same seed, the same random streams) started from an initial
actuation moved by :data:`PERTURBATION_M` = 1e-9 m: a random direction in the nq-dimensional
actuation space (every entry of ``q = [dL, c1, c2]`` per segment is a length in metres), scaled
to that Euclidean norm, drawn from the copy's own child seed, so that the ensemble is itself
deterministic.  1 nm is far below anything the navigation resolves (its wall grid is 1.5 mm,
its safety margin 0.5 mm) and far above rounding (about 2e-18 m at q ~ 1 cm): where copies
disagree, the outcome is as fragile as a change of machine.

The aggregates (:func:`ensemble_targets`, :func:`ensemble_totals`): per target the fraction of
copies that reached it and the spread (median, smallest, largest) of the time to target over
the copies that reached, of the smallest clearance, the deepest penetration, the contact
episodes and the wall contacts over all copies; per run the trials reached over all copies, and each copy's number of targets reached, its mean time
and its smallest clearance (copy ``j`` of every target is one full run: the spread of those is
what a re-run on another machine is expected to fall within).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "PERTURBATION_M",
    "check_ensemble",
    "perturbation",
    "spread",
    "mean_std",
    "contact_totals",
    "ensemble_targets",
    "ensemble_totals",
    "ensemble_markdown",
    "ensemble_csv",
    "ensemble_console",
    "ensemble_cells",
    "ensemble_bars",
    "ensemble_section",
]

#: Euclidean norm of a perturbed copy's change of the initial actuation (m).
PERTURBATION_M = 1e-9


def check_ensemble(n: object) -> int:
    """``n`` as an int: the number of copies per target, an integer >= 1 (1: the plain trial)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"ensemble must be an integer >= 1 (copies per target; 1 = the plain trial), got {n!r}")
    return int(n)


def perturbation(seed: np.random.SeedSequence, nq: int, size: float = PERTURBATION_M) -> np.ndarray:
    """A change of the initial actuation, shape (nq,), metres: a direction drawn uniformly on the
    unit sphere from ``seed`` (a ``numpy.random.SeedSequence``), scaled to Euclidean norm ``size``."""
    v = np.random.default_rng(seed).standard_normal(int(nq))
    return float(size) * v / float(np.linalg.norm(v))


def spread(values: Sequence[float]) -> dict[str, float] | None:
    """``{"median", "min", "max"}`` of ``values`` (None for none)."""
    if len(values) == 0:
        return None
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation of ``values`` ((None, None) for none, std 0 for one)."""
    if len(values) == 0:
        return None, None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def contact_totals(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Contact episodes and wall contacts of ``records`` (one per trial): mean, std and total
    per trial; the episode entries are None unless every record has ``contact_episodes``."""
    contacts = [float(r["wall_contacts"]) for r in records]
    episodes = [float(r["contact_episodes"]) for r in records if "contact_episodes" in r]
    cm, cs = mean_std(contacts)
    em, es = mean_std(episodes) if len(episodes) == len(records) else (None, None)
    return {
        "contact_episodes_mean": em,
        "contact_episodes_std": es,
        "contact_episodes_total": int(sum(episodes)) if em is not None else None,
        "wall_contacts_mean": cm,
        "wall_contacts_std": cs,
        "wall_contacts_total": int(sum(contacts)),
    }


def _by_target(copies: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """The records grouped by target (in the order the targets first appear), each group sorted
    by copy; every target must have the same copies 0..n-1."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in copies:
        groups.setdefault(str(r["name"]), []).append(r)
    want: list[int] | None = None
    for name, g in groups.items():
        g.sort(key=lambda r: int(r.get("copy", 0)))
        got = [int(r.get("copy", 0)) for r in g]
        if got != list(range(len(g))) or (want is not None and got != want):
            raise ValueError(f"target {name}: copies {got}, expected the same copies 0..n-1 for every target")
        want = got
    return groups


def ensemble_targets(copies: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per target, over its copies (trial records with ``name``, ``copy``, ``reached``,
    ``time_s``, ``min_clearance_m``, ``wall_contacts``, and where measured ``contact_episodes``
    and ``max_penetration_m``): ``n_copies``, ``reached`` (how many copies),
    ``reached_fraction``, ``reached_by_copy`` (bools in copy order), the spread (:func:`spread`)
    of ``time_s`` over the reached copies, and of ``min_clearance_m``, ``max_penetration_m``,
    ``contact_episodes``, ``wall_contacts`` and ``final_tip_error_m`` over all copies (None for
    a quantity the records lack)."""
    out = []
    for name, g in _by_target(copies).items():
        reached = [bool(r["reached"]) for r in g]
        out.append(
            {
                "name": name,
                "n_copies": len(g),
                "reached": int(sum(reached)),
                "reached_fraction": sum(reached) / len(g),
                "reached_by_copy": reached,
                "time_s": spread([float(r["time_s"]) for r in g if r["reached"]]),
                "min_clearance_m": spread([float(r["min_clearance_m"]) for r in g]),
                "max_penetration_m": spread([float(r["max_penetration_m"]) for r in g if "max_penetration_m" in r]),
                "contact_episodes": spread([float(r["contact_episodes"]) for r in g if "contact_episodes" in r]),
                "wall_contacts": spread([float(r["wall_contacts"]) for r in g]),
                "final_tip_error_m": spread([float(r["final_tip_error_m"]) for r in g if "final_tip_error_m" in r]),
            }
        )
    return out


def ensemble_totals(copies: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Totals over every trial of an ensemble run (records as for :func:`ensemble_targets`).

    Over all trials: ``n_targets``, ``n_copies``, ``n_trials``, ``reached_trials``,
    ``reached_fraction``, contact episodes and contacts per trial (``contact_episodes_mean`` /
    ``_std`` / ``_total``, None where the records lack them; ``wall_contacts_mean``/``_std``/
    ``_total``), time to target (``time_s_mean_reached``/``_std_reached`` over the reached
    trials), ``min_clearance_m``, ``max_penetration_m`` (None where the records lack it).
    Per copy (copy ``j`` of every target is one run): ``reached_per_copy``,
    ``time_s_mean_per_copy`` (None where it reached nothing), ``min_clearance_m_per_copy``.  Per
    target: ``targets_reached_by_all`` and ``_by_any`` (how many targets every copy / some copy
    reached) and ``targets_mixed`` (the names of the targets where the copies disagree)."""
    groups = _by_target(copies)
    if not groups:
        raise ValueError("an ensemble needs at least one trial record")
    n = len(next(iter(groups.values())))
    trials = [r for g in groups.values() for r in g]
    per_copy = [[g[j] for g in groups.values()] for j in range(n)]
    times = [float(r["time_s"]) for r in trials if r["reached"]]
    pens = [float(r["max_penetration_m"]) for r in trials if "max_penetration_m" in r]
    tm, tsd = mean_std(times)
    reached_by = {name: [bool(r["reached"]) for r in g] for name, g in groups.items()}
    return {
        "n_targets": len(groups),
        "n_copies": n,
        "n_trials": len(trials),
        "reached_trials": int(sum(bool(r["reached"]) for r in trials)),
        "reached_fraction": sum(bool(r["reached"]) for r in trials) / len(trials),
        **contact_totals(trials),
        "time_s_mean_reached": tm,
        "time_s_std_reached": tsd,
        "min_clearance_m": float(min(float(r["min_clearance_m"]) for r in trials)),
        "max_penetration_m": float(max(pens)) if pens and len(pens) == len(trials) else None,
        "reached_per_copy": [int(sum(bool(r["reached"]) for r in c)) for c in per_copy],
        "time_s_mean_per_copy": [mean_std([float(r["time_s"]) for r in c if r["reached"]])[0] for c in per_copy],
        "min_clearance_m_per_copy": [float(min(float(r["min_clearance_m"]) for r in c)) for c in per_copy],
        "targets_reached_by_all": int(sum(all(v) for v in reached_by.values())),
        "targets_reached_by_any": int(sum(any(v) for v in reached_by.values())),
        "targets_mixed": [name for name, v in reached_by.items() if any(v) and not all(v)],
    }


def _sp(s: Mapping[str, float] | None, scale: float = 1.0, digits: int = 1) -> str:
    """``median [min, max]`` of a :func:`spread` (times ``scale``), or ``-``."""
    if s is None:
        return "-"
    m, lo, hi = (scale * s[k] for k in ("median", "min", "max"))
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def ensemble_markdown(targets: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of :func:`ensemble_targets`: per target the copies reached and the
    spread, ``median [min, max]``, of time (reached copies), smallest clearance, deepest
    penetration, contact episodes and contacts."""
    lines = [
        "| target | reached | time to target (s) | smallest clearance (mm) | max penetration (mm) "
        "| contact episodes | wall contacts |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in targets:
        lines.append(
            f"| {t['name']} | {t['reached']}/{t['n_copies']} | {_sp(t['time_s'])} | "
            f"{_sp(t['min_clearance_m'], 1e3, 2)} | {_sp(t.get('max_penetration_m'), 1e3, 2)} | "
            f"{_sp(t.get('contact_episodes'), digits=0)} | {_sp(t['wall_contacts'], digits=0)} |"
        )
    return "\n".join(lines) + "\n"


_CSV_FIELDS = (
    "name",
    "n_copies",
    "reached",
    "reached_fraction",
    "time_s_median",
    "time_s_min",
    "time_s_max",
    "min_clearance_m_median",
    "min_clearance_m_min",
    "min_clearance_m_max",
    "max_penetration_m_median",
    "max_penetration_m_min",
    "max_penetration_m_max",
    "contact_episodes_median",
    "contact_episodes_min",
    "contact_episodes_max",
    "wall_contacts_median",
    "wall_contacts_min",
    "wall_contacts_max",
)


def ensemble_csv(targets: Sequence[Mapping[str, Any]], extra: Mapping[str, Any] | None = None) -> str:
    """CSV text of :func:`ensemble_targets`, one row per target (SI units; empty where a spread
    has no values); ``extra``: columns put first with the same value on every row (e.g. the run)."""
    extra = dict(extra or {})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*extra, *_CSV_FIELDS])
    for t in targets:
        row: list[Any] = [*extra.values(), t["name"], t["n_copies"], t["reached"], t["reached_fraction"]]
        for key in ("time_s", "min_clearance_m", "max_penetration_m", "contact_episodes", "wall_contacts"):
            s = t.get(key)
            row += ["" if s is None else repr(s[k]) for k in ("median", "min", "max")]
        w.writerow(row)
    return buf.getvalue()


def ensemble_console(targets: Sequence[Mapping[str, Any]]) -> str:
    """A short fixed-width table of :func:`ensemble_targets` for the terminal."""
    head = (
        f"{'target':<7} {'reached':>7}  {'time s: median [min, max]':<26} {'clearance mm: median [min, max]':<32} "
        f"{'episodes':<12} contacts"
    )
    rows = [head]
    for t in targets:
        rows.append(
            f"{t['name']:<7} {t['reached']:>3}/{t['n_copies']:<3}  {_sp(t['time_s']):<26} "
            f"{_sp(t['min_clearance_m'], 1e3, 2):<32} {_sp(t.get('contact_episodes'), digits=0):<12} "
            f"{_sp(t['wall_contacts'], digits=0)}"
        )
    return "\n".join(rows)


def _range(values: Sequence[float | None], scale: float = 1.0, digits: int = 1) -> str:
    """``lo–hi`` of the values that are not None (one value when they agree), or ``-``."""
    v = [scale * x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "-"
    lo, hi = f"{min(v):.{digits}f}", f"{max(v):.{digits}f}"
    return lo if lo == hi else f"{lo}–{hi}"


def ensemble_cells(totals: Mapping[str, Any]) -> tuple[str, str, str, str, str, str]:
    """The study table's cells of an ensemble run (:func:`ensemble_totals`): contact episodes
    and wall contacts per trial, reached, time to target (s), smallest clearance and deepest
    penetration (mm), over all trials; reached, time and clearance with their range over the
    copies in brackets (the targets reached per copy, the per-copy mean time, the per-copy
    smallest clearance)."""
    t = totals
    cm, cs, tm, tsd = (
        t[k] for k in ("wall_contacts_mean", "wall_contacts_std", "time_s_mean_reached", "time_s_std_reached")
    )
    em, es, pen = t.get("contact_episodes_mean"), t.get("contact_episodes_std"), t.get("max_penetration_m")
    episodes = "-" if em is None else f"{em:.1f} +- {es:.1f}"
    contacts = "-" if cm is None else f"{cm:.1f} +- {cs:.1f}"
    reached = f"{t['reached_trials']}/{t['n_trials']} ({_range(t['reached_per_copy'], digits=0)} of {t['n_targets']} per copy)"
    time = "-" if tm is None else f"{tm:.1f} +- {tsd:.1f} ({_range(t['time_s_mean_per_copy'])})"
    clear = f"{1e3 * t['min_clearance_m']:.1f} ({_range(t['min_clearance_m_per_copy'], 1e3, 2)})"
    penetration = "-" if pen is None else f"{1e3 * pen:.2f}"
    return episodes, contacts, reached, time, clear, penetration


def ensemble_bars(totals: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`ensemble_totals` in the keys of a plain run's totals (``reached`` and ``n_targets``
    count trials over all copies), for the study's bar chart."""
    return {**totals, "reached": totals["reached_trials"], "n_targets": totals["n_trials"]}


def ensemble_section(label: str, ens: Mapping[str, Any]) -> str:
    """A run's per-target ensemble table (``ens``: a summary's ``ensemble``) under a heading that
    says what the copies are."""
    t = ens["totals"]
    mixed = f"; the copies disagree on {', '.join(t['targets_mixed'])}" if t["targets_mixed"] else ""
    return (
        f"### {label}: {t['n_copies']} copies per target\n\n"
        f"Copy 0 is the plain trial; copies 1..{t['n_copies'] - 1} start {ens['perturbation']['norm_m']:g} m "
        f"(norm over the actuation) from it. Reached {t['reached_trials']} of {t['n_trials']} trials; targets "
        f"reached per copy: {', '.join(str(v) for v in t['reached_per_copy'])} of {t['n_targets']}{mixed}. "
        "Spreads are median [min, max] over the copies (time: over the copies that reached).\n\n"
        + ensemble_markdown(ens["targets"])
    )
