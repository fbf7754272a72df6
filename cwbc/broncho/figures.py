"""Figures of the navigation trials: tip paths in the tree, camera frames with detections, a GIF.

All PNG files are written atomically (:func:`cwbc.broncho.airway.save_figure`); the GIF through a
temporary file renamed into place.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model import backbone as model_backbone
from ..plotting import new_figure
from ..robot import RobotSpec
from .airway import VIEWS, Airway, draw_tree, save_figure
from .airway.registration import registration_displacement
from .camera import PinholeCamera, camera_pose_from_tip, render_depth

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from .navigation.episode import TargetResult

__all__ = ["plot_navigation_paths", "plot_camera_frames", "write_run_gif", "plot_mode_table", "plot_reregistration"]


def plot_navigation_paths(
    airway: Airway, results: Sequence[TargetResult], path: str | os.PathLike[str], title: str = "", dpi: int = 110
) -> Path:
    """The tree (anterior and lateral views) with every trial's tip path: green to a reached
    target, grey otherwise, red dots where a wall contact began."""
    fig = new_figure((13, 8))
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.5, 1.0]})
    for ax, (vname, h, xlabel) in zip(axes, VIEWS):
        draw_tree(ax, airway, h, alpha=0.8)
        for r in results:
            tip = np.asarray(r.log["tip"]) * 1e3
            color = "tab:green" if r.record["reached"] else "0.35"
            ax.plot(tip[:, h], -tip[:, 2], color=color, lw=1.2, zorder=7)
            c = np.asarray(r.log["in_contact"], dtype=bool)
            start = np.flatnonzero(c & ~np.concatenate([[False], c[:-1]]))
            if start.size:
                ax.plot(tip[start, h], -tip[start, 2], "o", color="tab:red", ms=4, zorder=8)
        ax.set_xlabel(xlabel)
        ax.set_title(vname)
    n = len(results)
    reached = sum(bool(r.record["reached"]) for r in results)
    contacts = sum(int(r.record["wall_contacts"]) for r in results)
    fig.suptitle(f"{title}  ({reached}/{n} reached, {contacts} wall contacts: red; green = reached, grey = not)")
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def plot_reregistration(
    results: Sequence[TargetResult], path: str | os.PathLike[str], title: str = "", dpi: int = 110
) -> Path:
    """The camera re-registration of every trial that ran it: the distance of the estimate from
    the roadmap's true offset at the tip over time (the truth: the misregistration's displacement
    ``R p + t - p`` at each tip position ``p``), beside the true offset's size (what navigating by
    the roadmap alone would be off by), in mm."""
    runs = [r for r in results if "reregistration_offset" in r.log]
    fig = new_figure((9, 4.5))
    ax = fig.subplots()
    for i, r in enumerate(runs):
        reg = r.record["registration"]
        true = registration_displacement(reg["rotation"], reg["translation_m"], r.log["tip"])
        err = np.linalg.norm(np.asarray(r.log["reregistration_offset"]) - true, axis=1) * 1e3
        time = np.asarray(r.log["t"])
        (line,) = ax.plot(time, err, lw=1.0, label=r.record["name"] if i < 10 else None)
        ax.plot(time, np.linalg.norm(true, axis=1) * 1e3, lw=0.8, ls=":", color=line.get_color())
    ax.set_xlabel("time (s)")
    ax.set_ylabel("offset error (mm)")
    ax.set_title(f"{title}  (solid: estimate's error; dotted: the roadmap's true offset at the tip)")
    if runs:
        ax.legend(fontsize=7, ncol=2, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def _draw_frame(ax: Axes, fr: dict[str, Any]) -> None:
    from matplotlib.patches import Rectangle

    ax.imshow(fr["intensity"], cmap="gray", vmin=0, vmax=1)
    chosen = fr.get("chosen")
    for d in fr.get("detections") or []:
        u0, v0, u1, v1 = d.box
        is_chosen = chosen is not None and d == chosen
        ax.add_patch(
            Rectangle(
                (u0, v0), u1 - u0, v1 - v0, fill=False, lw=2 if is_chosen else 1, ec="lime" if is_chosen else "orange"
            )
        )
        ax.text(u0, v0 - 1, f"{d.score:.2f}", color="lime" if is_chosen else "orange", fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_camera_frames(
    frames: Sequence[dict[str, Any]], path: str | os.PathLike[str], title: str = "", dpi: int = 110
) -> Path:
    """Camera frames (shaded image) with the detected lumens (orange) and the chosen one (green),
    above the monocular depth estimate of each."""
    n = max(1, len(frames))
    fig = new_figure((2.4 * n, 5.2))
    axes = np.atleast_2d(fig.subplots(2, n, squeeze=False))
    for j, fr in enumerate(frames):
        _draw_frame(axes[0, j], fr)
        axes[0, j].set_title(f"t = {fr['t']:.1f} s\n{fr.get('branch', '')}", fontsize=8)
        axes[1, j].imshow(fr["estimate"], cmap="magma")
        axes[1, j].set_xticks([])
        axes[1, j].set_yticks([])
    axes[0, 0].set_ylabel("camera + detections", fontsize=8)
    axes[1, 0].set_ylabel("monocular depth\n(unknown scale)", fontsize=8)
    fig.suptitle(title or "camera frames")
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def write_run_gif(
    airway: Airway,
    result: TargetResult,
    path: str | os.PathLike[str],
    n_frames: int = 60,
    fps: int = 8,
    camera: PinholeCamera | None = None,
    spec: RobotSpec | None = None,
) -> Path:
    """An animated GIF of one trial: the robot's body and trail in the tree (anterior view) and the
    tip camera's view, ``n_frames`` evenly spaced steps.  Written atomically."""
    from matplotlib.animation import PillowWriter

    spec = RobotSpec.default() if spec is None else spec
    camera = PinholeCamera() if camera is None else camera
    log = result.log
    N = len(log["t"])
    idx = np.unique(np.linspace(0, N - 1, min(n_frames, N)).round().astype(int))
    fig = new_figure((10, 5))
    ax_tree, ax_cam = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1.0]})
    draw_tree(ax_tree, airway, 0, alpha=0.8, targets=False)
    tp = airway.target(result.record["name"]).point * 1e3
    ax_tree.plot(tp[0], -tp[2], "*", color="tab:blue", ms=12, zorder=9)
    tip = np.asarray(log["tip"]) * 1e3
    (trail_line,) = ax_tree.plot([], [], color="0.3", lw=1, zorder=7)
    (body_line,) = ax_tree.plot([], [], color="tab:orange", lw=3, zorder=8)
    ax_tree.set_xlabel("x (mm)")
    ax_tree.set_title(f"{result.record['name']}")
    img = ax_cam.imshow(np.zeros((camera.height, camera.width)), cmap="gray", vmin=0, vmax=1)
    ax_cam.set_xticks([])
    ax_cam.set_yticks([])
    txt = ax_cam.set_title("")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.gif")
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(tmp), dpi=70):
        for i in idx:
            X = np.asarray(log["backbone"][i]) * 1e3
            body_line.set_data(X[:, 0], -X[:, 2])
            trail_line.set_data(tip[: i + 1, 0], -tip[: i + 1, 2])
            Tb = np.asarray(log["base"][i])
            _, R = model_backbone(spec, log["q"][i], 1, frames=True)
            R_tip = Tb[:3, :3] @ R[-1]
            frame = render_depth(airway, camera, camera_pose_from_tip(np.asarray(log["tip"][i]), R_tip))
            img.set_data(frame.intensity)
            c = "CONTACT" if bool(log["in_contact"][i]) else f"clearance {log['clearance'][i] * 1e3:.1f} mm"
            txt.set_text(f"t = {log['t'][i]:.1f} s, {c}")
            writer.grab_frame()
    os.replace(tmp, path)
    return path


def plot_mode_table(rows: Sequence[dict[str, Any]], path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Bar charts of contacts per trial, targets reached, time and the smallest body-to-wall
    clearance per mode (``rows``: one dict per mode with ``label`` and the ``totals`` of its
    summary, and optionally ``setup``: how the run departs from the default, shown as the title)."""
    fig = new_figure((15, 4))
    axes = fig.subplots(1, 4)
    labels = [r["label"] for r in rows]
    x = np.arange(len(rows))
    tot = [r["totals"] for r in rows]

    def mean_std_bars(ax: Any, key: str, color: str) -> None:
        # one bar per mode: the totals' key with {} -> "mean", its error bar with {} -> "std" (None: 0)
        mean, std = key.format("mean"), key.format("std")
        ax.bar(x, [t[mean] or 0 for t in tot], yerr=[t[std] or 0 for t in tot], color=color, capsize=4)

    mean_std_bars(axes[0], "wall_contacts_{}", "tab:red")
    axes[0].set_title("wall contacts per trial")
    axes[1].bar(x, [t["reached"] for t in tot], color="tab:green")
    axes[1].set_title(f"targets reached (of {tot[0]['n_targets'] if tot else 0})")
    mean_std_bars(axes[2], "time_s_{}_reached", "tab:blue")
    axes[2].set_title("time to target, s (reached trials)")
    mc = [1e3 * t["min_clearance_m"] for t in tot]
    axes[3].bar(x, mc, color=["tab:purple" if v >= 0 else "tab:red" for v in mc])
    axes[3].axhline(0.0, color="k", lw=0.8)
    axes[3].set_title("smallest clearance, mm (< 0: in the wall)", fontsize=10)
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=20, fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    setups = sorted({r["setup"] for r in rows if r.get("setup")})
    if setups:  # a run off the default set-up (plant, learned model, ablations) says so
        fig.suptitle("; ".join(setups), fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi)
