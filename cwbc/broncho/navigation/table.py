"""The study's table: the paper's numbers (:data:`PAPER`), the runs of a study
(:data:`STUDY_RUNS`, the tip-only ablation :data:`TIP_RUN`, :func:`study_runs`), their folders,
the target-by-target comparison (:func:`paired`), the set-up a run departs from the default in
(:func:`_setup`) and the markdown table (:func:`study_table`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from .config import MODES, is_assisted
from .ensemble import ensemble_cells, ensemble_section

__all__ = ["PAPER", "STUDY_RUNS", "TIP_RUN", "ALL_RUNS", "study_runs", "run_folder", "paired", "study_table"]


#: The paper's Table (Kasaei et al. 2025, bronchoscopy experiment): contacts per trial (mean, std),
#: targets reached of 18, time (mean, std) in seconds; the modes' relative changes vs balanced.
class _PaperRow(TypedDict):
    """One mode of the paper's Table: contacts per trial and time (mean, std), targets reached."""

    contacts: tuple[float, float]
    reached: int
    time_s: tuple[float, float]


PAPER: dict[str, Any] = {
    "joystick": {"contacts": (7.4, 2.0), "reached": 12, "time_s": (61.0, 8.0)},
    "assisted": {"contacts": (2.3, 1.1), "reached": 18, "time_s": (54.0, 6.0)},
    "clearance_vs_balanced_contacts": -0.30,
    "advance_vs_balanced_time": -0.10,
}

STUDY_RUNS = (("joystick", "balanced"), ("assisted", "balanced"), ("assisted", "clearance"), ("assisted", "advance"))

#: The tip-only ablation's run: the assisted pipeline with the tip-only MPPI, balanced task.
TIP_RUN = ("assisted-tip", "balanced")

#: Every run a study folder can hold (what ``cwbc broncho table`` looks for).
ALL_RUNS = (*STUDY_RUNS, TIP_RUN)


def study_runs(modes: str | Sequence[str]) -> tuple[tuple[str, str], ...]:
    """The (mode, task) runs of a study over ``modes`` (names of :data:`MODES`, a sequence or one
    comma-separated string), in the order of :data:`ALL_RUNS`: ``joystick`` its one run,
    ``assisted`` its three tasks (balanced, clearance, advance), ``assisted-tip`` the balanced
    task (the ablation is judged against assisted/balanced)."""
    names = [m.strip() for m in modes.split(",") if m.strip()] if isinstance(modes, str) else [str(m) for m in modes]
    bad = [m for m in names if m not in MODES]
    if bad or not names:
        raise ValueError(f"modes must name one or more of {', '.join(MODES)}, got {modes!r}")
    return tuple(r for r in ALL_RUNS if r[0] in names)


def run_folder(mode: str, task: str) -> str:
    """The folder of one (mode, task) run in a study: ``joystick``, ``assisted-<task>`` or
    ``assisted-tip-<task>``."""
    return mode if mode == "joystick" else f"{mode}-{task}"


def _fmt(mean: float | None, std: float | None, digits: int = 1) -> str:
    if mean is None:
        return "-"
    return f"{mean:.{digits}f} +- {std:.{digits}f}" if std is not None else f"{mean:.{digits}f}"


def _brief(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The per-target fields of a study row (those a record has: older summaries lack the
    episodes and the penetration)."""
    keys = (
        "name",
        "reached",
        "contact_episodes",
        "wall_contacts",
        "max_penetration_m",
        "min_clearance_m",
        "time_s",
        "path_length_m",
    )
    return [{k: r[k] for k in keys if k in r} for r in records]


def paired(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Compare two runs target by target: on the targets both reached, the total time of ``a``
    relative to ``b`` (``time_change``, a fraction), and over all common targets the mean of each
    trial's smallest clearance (m).  Means over different sets of reached targets mislead when
    one mode fails on the hard targets the other reaches slowly."""
    ra, rb = {r["name"]: r for r in a}, {r["name"]: r for r in b}
    common = [n for n in ra if n in rb]
    both = [n for n in common if ra[n]["reached"] and rb[n]["reached"]]
    ta, tb = sum(ra[n]["time_s"] for n in both), sum(rb[n]["time_s"] for n in both)
    return {
        "both_reached": len(both),
        "n_common": len(common),
        "time_change": (ta / tb - 1.0) if both and tb > 0 else None,
        "mean_min_clearance_m": (
            float(np.mean([ra[n]["min_clearance_m"] for n in common])) if common else None,
            float(np.mean([rb[n]["min_clearance_m"] for n in common])) if common else None,
        ),
    }


def _setup(
    mode: str,
    cfg: Mapping[str, Any] | None,
    controller_model: str | None = None,
    phantom: Mapping[str, Any] | None = None,
) -> str:
    """How a run departs from the default set-up ("" when it does not): a randomized or loaded
    phantom (``phantom``: the summary's record of it), the plant, and for the assisted mode the
    learned model, the shape feedback and the safety filter."""
    cfg = cfg or {}
    phantom = phantom or {}
    plant = cfg.get("plant", "nominal")
    parts = []
    if phantom.get("seed") is not None:
        parts.append(f"phantom seed {phantom['seed']}")
    elif phantom.get("file"):
        parts.append(f"phantom from {Path(str(phantom['file'])).name}")
    if plant != "nominal":
        parts.append(f"{plant} plant")
    if cfg.get("wall", "rigid") != "rigid":
        parts.append(f"{cfg['wall']} wall")
    if is_assisted(mode):
        if controller_model and controller_model != "kinematic":
            parts.append("learned model")
        if plant != "nominal" and not cfg.get("shape_feedback", True):
            parts.append("no shape feedback")
        if "shield_margin" in cfg and cfg["shield_margin"] is None:
            parts.append("no safety filter")
    if cfg.get("registration_error"):
        parts.append(f"{1e3 * float(cfg['registration_error']):g} mm registration error")
    return ", ".join(parts)


def study_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of the study (ours beside the paper's); a run that departs from the
    default set-up (plant, shape feedback, safety filter) says so after its label."""
    lines = [
        "| mode | contact episodes / trial | wall contacts / trial | reached | time to target (s) | min clearance (mm) "
        "| max penetration (mm) | paper contacts | paper reached | paper time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = r["totals"]
        p: _PaperRow | None = (
            PAPER["joystick"]
            if r["mode"] == "joystick"
            else (PAPER["assisted"] if r["mode"] == "assisted" and r["task"] == "balanced" else None)
        )
        pc = _fmt(*p["contacts"]) if p else "-"
        pr = f"{p['reached']}/18" if p else "-"
        pt = _fmt(*p["time_s"], digits=0) if p else "-"
        label = r["label"] + (f" ({r['setup']})" if r.get("setup") else "")
        if r.get("ensemble"):  # rates and spreads over every copy of every target
            cells = " | ".join(ensemble_cells(r["ensemble"]["totals"]))
        else:
            pen = t.get("max_penetration_m")
            cells = (
                f"{_fmt(t.get('contact_episodes_mean'), t.get('contact_episodes_std'))} | "
                f"{_fmt(t['wall_contacts_mean'], t['wall_contacts_std'])} | {t['reached']}/{t['n_targets']} | "
                f"{_fmt(t['time_s_mean_reached'], t['time_s_std_reached'])} | {t['min_clearance_m'] * 1e3:.1f} | "
                + ("-" if pen is None else f"{pen * 1e3:.2f}")
            )
        lines.append(f"| {label} | {cells} | {pc} | {pr} | {pt} |")
    ens = [r for r in rows if r.get("ensemble")]
    # the comparisons of the tasks: over all copies where a run is an ensemble
    by = {(r["mode"], r["task"]): (r["ensemble"]["totals"] if r.get("ensemble") else r["totals"]) for r in rows}
    bal = by.get(("assisted", "balanced"))
    notes = []
    if bal and ("assisted", "clearance") in by and bal["wall_contacts_mean"]:
        c = by[("assisted", "clearance")]["wall_contacts_mean"]
        notes.append(
            f"clearance vs balanced: contacts {100 * (c / bal['wall_contacts_mean'] - 1):+.0f} % (paper -30 %)"
        )
    elif bal and ("assisted", "clearance") in by:
        c = by[("assisted", "clearance")]["wall_contacts_mean"]
        notes.append(
            f"clearance vs balanced: contacts {c:.2f} vs {bal['wall_contacts_mean']:.2f} per trial (paper -30 %)"
        )
    if (
        bal
        and ("assisted", "advance") in by
        and bal["time_s_mean_reached"]
        and by[("assisted", "advance")]["time_s_mean_reached"]
    ):
        a = by[("assisted", "advance")]["time_s_mean_reached"]
        notes.append(f"advance vs balanced: time {100 * (a / bal['time_s_mean_reached'] - 1):+.0f} % (paper -10 %)")
    recs = {(r["mode"], r["task"]): r.get("targets") for r in rows}
    base = recs.get(("assisted", "balanced"))
    for task in ("clearance", "advance"):
        other = recs.get(("assisted", task))
        cmp = paired(other, base) if base and other else None
        if cmp and cmp["n_common"]:
            ch = cmp["time_change"]
            ca, cb = cmp["mean_min_clearance_m"]
            notes.append(
                f"{task} vs balanced, target by target{' (copy 0)' if ens else ''}: time "
                f"{'-' if ch is None else f'{100 * ch:+.0f} %'} on the {cmp['both_reached']} targets both reached; "
                f"mean smallest clearance per trial {1e3 * ca:.2f} vs {1e3 * cb:.2f} mm"
            )
    tip = recs.get(TIP_RUN)
    if base and tip:
        cmp = paired(tip, base)
        if cmp["n_common"]:
            ra, rb = ({r["name"]: r for r in x} for x in (tip, base))
            common = [n for n in ra if n in rb]
            ep = [
                float(np.mean([d[n]["contact_episodes"] for n in common]))
                if all("contact_episodes" in d[n] for n in common)
                else None
                for d in (ra, rb)
            ]
            eps = "" if None in ep else f"; contact episodes per trial {ep[0]:.2f} vs {ep[1]:.2f}"
            notes.append(
                f"tip-only MPPI (assisted-tip) vs whole-body (assisted/balanced), target by target"
                f"{' (copy 0)' if ens else ''}: reached {sum(bool(ra[n]['reached']) for n in common)} vs "
                f"{sum(bool(rb[n]['reached']) for n in common)} of {len(common)}{eps}"
            )
    if ens:
        notes.insert(
            0,
            "ensemble rows: every target run as copies (copy 0 the plain trial, the others from an initial "
            "actuation 1e-9 m away); reached counts trials over all copies, with the range of targets reached "
            "per copy; contacts, time and clearance over all trials, with the range over the copies in brackets",
        )
    sections = "".join("\n" + ensemble_section(r["label"], r["ensemble"]) for r in ens)
    return "\n".join(lines) + ("\n\n" + "\n".join(f"- {n}" for n in notes) if notes else "") + "\n" + sections
