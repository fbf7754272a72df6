"""Reports of tele-operation: the ``teleop`` scenario's summary hook and efficiency figure,
and the figures of a recorded live session.

* :func:`teleop_report` -- hook of the simulation runner for the ``teleop`` scenario
  (:func:`cwbc.sim.scenarios.teleop_trial`): the efficiency per trial and its definitions in
  ``summary.json``, :func:`efficiency_figure` as ``efficiency.png``;
* :func:`replay_control` -- a ``cwbc control`` log (:mod:`cwbc.teleop.session`) as figures
  (errors, actuation, 3D snapshots, GIF) and ``replay.json``; ``cwbc replay`` calls it for
  control logs (run-robot logs: :func:`cwbc.teleop.replay.replay`).  It draws the snapshots
  and the GIF with the trial figures of :mod:`cwbc.sim.plots`, which is why it lives in sim.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_json_atomic
from ..plotting import new_figure, save_png
from ..teleop.complexity import COMPLEXITY_DEFINITION, ERROR_RESOLUTION, command_complexity
from ..teleop.replay import load_control_log
from ..teleop.session import metrics_from_arrays
from .plots import TrialRecord, snapshots, trial_gif

__all__ = ["efficiency_figure", "teleop_report", "replay_control"]


def efficiency_figure(trials: Sequence[TrialRecord], path: str | Path) -> Path:
    """Bar figure of the efficiency eta per trial (like the paper's), with E and C per bar."""
    eta = np.array([r.metrics["eta"] for r in trials])
    C = np.array([r.metrics["complexity_C"] for r in trials])
    et = np.array([r.metrics["final_tip_error_m"] for r in trials]) * 1e3
    es = np.array([r.metrics["final_shape_error_m"] for r in trials]) * 1e3
    fig = new_figure((max(5.0, 0.7 * len(trials) + 2), 3.8))
    ax = fig.add_subplot(1, 1, 1)
    idx = np.arange(len(trials))
    ax.bar(idx, eta, color="tab:green", alpha=0.8)
    for i in idx:
        ax.text(i, eta[i], f"C={C[i]:.1f}", ha="center", va="bottom", fontsize=7)  # type: ignore[arg-type]  # a numpy integer is a number
    ax.set_xticks(idx, [str(r.index) for r in trials])
    ax.set_xlabel("trial")
    ax.set_ylabel("efficiency eta = 1 / (E C)  [1/m]")
    ax.set_title(
        f"tele-operation: final tip {et.mean():.2f} mm, shape {es.mean():.2f} mm (mean); "
        f"max/min eta = {eta.max() / eta.min():.1f}",
        fontsize=9,
    )
    ax.grid(axis="y", alpha=0.3)
    return save_png(fig, Path(path))


def teleop_report(trials: Sequence[TrialRecord], summary: dict[str, Any], out: Path | None) -> list[Path]:
    """Scenario hook of the runner: adds the efficiency and its definitions to the summary and,
    with ``out``, writes ``efficiency.png``."""
    eta = [float(r.metrics["eta"]) for r in trials]
    summary.setdefault("definitions", {}).update(
        {
            "complexity_C": COMPLEXITY_DEFINITION,
            "eta": (
                f"efficiency 1 / (E C), 1/m, with E = mean of the final tip and shape errors, floored at "
                f"{ERROR_RESOLUTION} m (eta_tip, eta_shape: E = the final tip / shape error)"
            ),
            "final_tip_error_m / final_shape_error_m": "at the last sample; the operator model is idle for its last 1.5 s",
            "teleop reference": "the controller sees only the virtual robot's present backbone and tip, held over its horizon",
        }
    )
    floored = int(sum(float(r.metrics.get("eta_floored", 0.0)) for r in trials))
    summary["eta"] = {
        "per_trial": eta,
        "mean": float(np.mean(eta)),
        "std": float(np.std(eta)),
        "max_over_min": float(max(eta) / min(eta)) if min(eta) > 0 else None,
        "trials_below_resolution": floored,
        "note": (
            f"in {floored} of {len(trials)} trials E is below the {ERROR_RESOLUTION * 1e3:g} mm shape-sensing "
            "resolution: there eta = 1 / (resolution C) measures only the reference's complexity; compare E and C"
        )
        if floored
        else "E is above the shape-sensing resolution in every trial",
    }
    if out is None:
        return []
    out.mkdir(parents=True, exist_ok=True)
    return [efficiency_figure(trials, out / "efficiency.png")]


# ----------------------------------------------------------------------------- replay of a live session
@dataclass
class _TrialView:
    """What :mod:`cwbc.sim.plots` draws (``arrays`` with t, tip, tip_ref, backbone, shape_ref)."""

    arrays: dict[str, np.ndarray]
    index: int = 0
    scenario: str = "control"
    metrics: dict[str, float] = field(default_factory=dict)


def replay_control(
    log_path: str | os.PathLike[str], out_dir: str | os.PathLike[str], gif: bool = True
) -> dict[str, Any]:
    """Figures (``errors.png`` with the mode changes marked, ``actuation.png``, ``snapshots.png``),
    ``replay.gif`` and ``replay.json`` from a control log into ``out_dir``; returns the statistics
    (with ``figures``)."""
    header, spec, a, commands, end = load_control_log(log_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stats = metrics_from_arrays(a, spec)
    stats.update(
        {
            "cycles": int(a["t"].size),
            "log": str(log_path),
            "plant": header.get("plant"),
            "operator": header.get("operator"),
            "modes_used": header["mode_labels"],
            "commands": len(commands),
            "rejected": sum(1 for c in commands if not c.get("accepted")),
            "complete": end is not None,
            "stop_reason": (end or {}).get("stop_reason"),
            "stop": {"reason": (end or {}).get("stop_reason"), "message": "control session"},
            "bad_frames": 0,
            "loop_rate_hz": ((end or {}).get("summary") or {}).get("loop_rate_hz") or 0.0,
        }
    )
    if a["t"].size > 1:
        L = float(sum(s.l0 for s in spec.segments))
        cx = command_complexity(a["shape_ref"], float(np.median(np.diff(a["t"]))), L)
        stats["complexity_C"] = cx["C"]
        e = max(0.5 * (stats["final_tip_error_m"] + stats["final_shape_error_m"]), ERROR_RESOLUTION)
        stats["eta"] = 1.0 / (e * cx["C"])
    figs: list[str] = []
    mode_changes = [c for c in commands if c.get("accepted") and c.get("kind") == "manager"]
    panels = [("tip_error", "tip error [mm]"), ("shape_error", "shape error [mm]")]
    if "clearance" in a:
        panels.append(("clearance", "min clearance [mm]"))
    fig = new_figure((8, 2.3 * len(panels) + 0.6))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (key, label) in zip(axes, panels):
        ax.plot(a["t"], a[key] * 1e3, lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        for c in mode_changes:
            ax.axvline(c["t"], color="tab:orange", ls="--", lw=0.8)
    for c in mode_changes:
        axes[0].text(
            c["t"], axes[0].get_ylim()[1], " " + str(c["text"]), rotation=90, va="top", fontsize=6, color="tab:orange"
        )
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(
        f"{Path(log_path).name}: plant {header.get('plant')}, operator {header.get('operator')} (dashed: mode changes)",
        fontsize=9,
    )
    figs.append(str(save_png(fig, out / "errors.png")))
    fig = new_figure((11, 2.2 * spec.n_segments))
    axs = fig.subplots(spec.n_segments, 3, sharex=True, squeeze=False)
    labels = spec.q_labels()
    for j in range(spec.nq):
        ax = axs[j // 3][j % 3]
        ax.plot(a["t"], a["q_virtual"][:, j] * 1e3, "g--", lw=1, label="virtual")
        ax.plot(a["t"], a["q_cmd"][:, j] * 1e3, lw=1, label="command")
        ax.axhline(spec.q_min[j] * 1e3, color="0.6", lw=0.6)
        ax.axhline(spec.q_max[j] * 1e3, color="0.6", lw=0.6)
        ax.set_ylabel(f"{labels[j]} [mm]", fontsize=8)
    axs[0][0].legend(fontsize=7)
    figs.append(str(save_png(fig, out / "actuation.png")))
    view = _TrialView(
        {
            "t": a["t"],
            "tip": a["tip"],
            "tip_ref": a["tip_ref"],
            "backbone": a["backbone"],
            "shape_ref": a["shape_ref"],
            "tip_error": a["tip_error"],
        }
    )
    obs = (header.get("config") or {}).get("obstacles") or []
    if obs:  # static spheres, drawn in every frame
        centers = np.array([c for c, _ in obs], dtype=float)
        view.arrays["obstacles"] = np.broadcast_to(centers, (a["t"].size, *centers.shape))
        view.arrays["obstacle_radius"] = np.array([r for _, r in obs], dtype=float)
    figs.append(str(snapshots(view, out / "snapshots.png", title=f"{Path(log_path).name}")))
    if gif:
        figs.append(str(trial_gif(view, out / "replay.gif", frames=30)))
    stats["figures"] = figs
    write_json_atomic(out / "replay.json", stats)
    return stats
