"""Figures of a simulation run (matplotlib, Agg; no display needed).

* ``error_over_time.png``: tip error (mm) over time, mean across trials with a +-1 std band
  and the min-max envelope; reaching adds the shape error, obstacles the clearance.
* ``snapshots.png``: 3D snapshots of trial 0 like the paper's figures -- reference (green
  dashed), body (solid), tip (red marker), obstacles (spheres) / target shape.
* ``trial_000.gif``: an animation of trial 0 (pillow writer).

Every file is written atomically (temporary file + rename).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..plotting import new_figure as _figure
from ..plotting import save_png as _save_png
from ..robot import RobotSpec

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes

__all__ = ["TrialRecord", "error_over_time", "snapshots", "trial_gif", "scenario_figures"]


class TrialRecord(Protocol):
    """What the figures read of a trial: a :class:`~cwbc.sim.trial.TrialResult`, or a view of a
    recorded session with the same fields."""

    @property
    def index(self) -> int: ...

    @property
    def scenario(self) -> str: ...

    @property
    def arrays(self) -> Mapping[str, np.ndarray]: ...

    @property
    def metrics(self) -> Mapping[str, float]: ...


def _band(ax: Axes, t: np.ndarray, series: np.ndarray, color: str, label: str) -> None:
    mean = series.mean(axis=0)
    std = series.std(axis=0)
    ax.fill_between(t, series.min(axis=0), series.max(axis=0), color=color, alpha=0.12, lw=0, label="min-max")
    ax.fill_between(t, np.maximum(mean - std, 0), mean + std, color=color, alpha=0.3, lw=0, label="mean +- std")
    ax.plot(t, mean, color=color, lw=1.6, label=label)


def error_over_time(
    trials: Sequence[TrialRecord], path: str | os.PathLike[str], title: str = "", settle_threshold: float | None = None
) -> Path:
    """Tip error (and shape error / clearance where present) over time across trials.

    With a reference shape (reaching) and ``settle_threshold`` (m), the settling threshold is drawn.
    """
    a0 = trials[0].arrays
    t = a0["t"]
    panels = [("tip_error", "tip error [mm]", "tab:red")]
    if "shape_error" in a0:
        panels.append(("shape_error", "shape error [mm]", "tab:blue"))
    if "clearance" in a0:
        panels.append(("clearance", "backbone-obstacle clearance [mm]", "tab:purple"))
    fig = _figure((7.5, 2.6 * len(panels) + 0.4))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (key, ylabel, color) in zip(axes, panels):
        series = np.stack([tr.arrays[key] for tr in trials]) * 1e3
        _band(ax, t, series, color, f"mean of {len(trials)} trial(s)")
        if key == "clearance":
            thr = 20.0
            ax.axhline(thr, color="k", ls="--", lw=1, label="20 mm safety distance")
            ax.set_ylim(bottom=min(0.0, float(series.min()) - 2))
        else:
            if settle_threshold is not None and "shape_error" in a0:
                ax.axhline(settle_threshold * 1e3, color="k", ls=":", lw=1, label="settling threshold")
            ax.set_ylim(bottom=0)
            pos = series[series > 0]
            if pos.size and series.max() > 20 * np.median(series):
                ax.set_yscale("symlog", linthresh=1.0)
                ax.set_ylim(bottom=0)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    return _save_png(fig, Path(path))


def _sphere_mesh(c: np.ndarray, r: float, n: int = 14) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2 + 1))
    return c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v), c[2] + r * np.cos(v)


def _limits(arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, float]:
    pts = [arrays["backbone"].reshape(-1, 3), arrays["tip_ref"], np.zeros((1, 3))]
    if "obstacles" in arrays:
        pts.append(arrays["obstacles"].reshape(-1, 3))
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    return 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.05 + 1e-3


# ax: a 3D axes (mpl_toolkits.mplot3d), which matplotlib's add_subplot(projection="3d") types as plain Axes
def _draw_frame(ax: Any, arrays: Mapping[str, np.ndarray], k: int, center: np.ndarray, half: float) -> None:
    mm = 1e3
    ref = arrays["tip_ref"] * mm
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "g--", lw=1.2, label="reference")
    if "shape_ref" in arrays:
        sr = arrays["shape_ref"] if arrays["shape_ref"].ndim == 2 else arrays["shape_ref"][k]  # (N, m, 3): per step
        sr = np.vstack([np.zeros((1, 3)), sr]) * mm
        ax.plot(sr[:, 0], sr[:, 1], sr[:, 2], color="g", alpha=0.5, lw=3, label="reference shape")
    path = arrays["tip"][: k + 1] * mm
    ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:red", lw=0.8, alpha=0.6)
    body = np.vstack([np.zeros((1, 3)), arrays["backbone"][k]]) * mm
    ax.plot(body[:, 0], body[:, 1], body[:, 2], color="tab:blue", lw=2.5, label="body")
    ax.scatter(*body[-1], color="red", s=25, depthshade=False, label="tip")
    ax.scatter(*ref[k], color="g", marker="x", s=25, depthshade=False)
    if "obstacles" in arrays:
        colors = ["tab:blue", "m", "tab:orange", "tab:cyan"]
        for i, (c, r) in enumerate(zip(arrays["obstacles"][k], arrays["obstacle_radius"])):
            ax.plot_surface(*_sphere_mesh(c * mm, float(r) * mm), color=colors[i % len(colors)], alpha=0.35, lw=0)
    lo, hi = (center - half) * mm, (center + half) * mm
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(min(lo[2], 0.0), hi[2])
    ax.set_box_aspect((1, 1, (hi[2] - min(lo[2], 0.0)) / (hi[0] - lo[0])))
    ax.set_xlabel("x [mm]", fontsize=7)
    ax.set_ylabel("y [mm]", fontsize=7)
    ax.set_zlabel("z [mm]", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title(f"t = {arrays['t'][k]:.2f} s, tip error {arrays['tip_error'][k] * mm:.1f} mm", fontsize=8)


def snapshots(trial: TrialRecord, path: str | os.PathLike[str], n: int = 4, title: str = "") -> Path:
    """3D snapshots of one trial at ``n`` times: evenly spaced (the last is the end of the run),
    or, for reaching (a fixed target), geometrically spaced so the fast transient is visible."""
    a = trial.arrays
    N = a["t"].size
    if "shape_ref" in a and a["shape_ref"].ndim == 2:
        ks = np.unique(np.geomspace(1, N, n).round().astype(int) - 1)
    else:
        ks = np.unique(np.linspace(0, N - 1, n + 1)[1:].round().astype(int))
    center, half = _limits(a)
    fig = _figure((3.4 * len(ks), 3.8))
    for i, k in enumerate(ks):
        ax = fig.add_subplot(1, len(ks), i + 1, projection="3d")
        _draw_frame(ax, a, int(k), center, half)
        ax.view_init(elev=22, azim=-60)
        if i == 0:
            ax.legend(loc="upper left", fontsize=6)
    if title:
        fig.suptitle(title)
    return _save_png(fig, Path(path))


def trial_gif(trial: TrialRecord, path: str | os.PathLike[str], frames: int = 50, fps: int = 10) -> Path:
    """Animated GIF of one trial (``frames`` evenly spaced steps), written atomically."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    a = trial.arrays
    N = a["t"].size
    ks = np.unique(np.linspace(0, N - 1, min(frames, N)).round().astype(int))
    center, half = _limits(a)
    fig = _figure((4.2, 4.2))
    ax = fig.add_subplot(1, 1, 1, projection="3d")

    def draw(i: int) -> list[Artist]:
        ax.cla()
        _draw_frame(ax, a, int(ks[i]), center, half)
        ax.view_init(elev=22, azim=-60 + 40 * i / max(len(ks) - 1, 1))
        return []

    anim = FuncAnimation(fig, draw, frames=len(ks), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".gif", dir=path.parent)
    os.close(fd)
    try:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=85)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def scenario_figures(
    trials: Sequence[TrialRecord],
    spec: RobotSpec,
    out: str | os.PathLike[str],
    gif: bool = True,
    settle_threshold: float | None = None,
) -> list[Path]:
    """All figures of one scenario's trials into ``out``; returns the paths written."""
    out = Path(out)
    name = trials[0].scenario
    paths = [
        error_over_time(
            trials,
            out / "error_over_time.png",
            title=f"{name}: {len(trials)} trial(s)",
            settle_threshold=settle_threshold,
        ),
        snapshots(trials[0], out / "snapshots.png", title=f"{name}, trial 0"),
    ]
    if gif:
        paths.append(trial_gif(trials[0], out / f"trial_{trials[0].index:03d}.gif"))
    return paths
