"""The phantom's figure: the lumen of every branch projected on two views, with the targets
(:func:`draw_tree`, :func:`plot_airway`), written atomically (:func:`save_figure`)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...io import write_bytes_atomic
from ...plotting import new_figure
from .anatomy import level_of
from .tree import Airway

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["VIEWS", "draw_tree", "save_figure", "plot_airway"]

_LEVEL_COLORS = {
    "trachea": "#c9a3a3",
    "main": "#d8b0b0",
    "lobar": "#e2bfbf",
    "segmental": "#ecd0d0",
    "subsegmental": "#f3e1e1",
}


def draw_tree(ax: Axes, airway: Airway, hcoord: int = 0, alpha: float = 1.0, targets: bool = True) -> None:
    """Draw the lumen of every branch on a matplotlib axis, projected on (``hcoord``, -z) in
    millimetres (``hcoord`` 0: anterior view, 1: lateral view; superior up), with the targets."""
    from matplotlib.patches import Circle, Polygon

    for b in airway.branches:
        try:
            level = level_of(b.name)
        except ValueError:
            level = "subsegmental"
        color = _LEVEL_COLORS[level]
        P = np.stack([b.points[:, hcoord], -b.points[:, 2]], axis=1) * 1e3
        R = b.radius * 1e3
        for j in range(len(P) - 1):
            seg = P[j + 1] - P[j]
            L = np.linalg.norm(seg)
            if L > 0:
                nrm = np.array([-seg[1], seg[0]]) / L
                quad = [P[j] + nrm * R[j], P[j + 1] + nrm * R[j + 1], P[j + 1] - nrm * R[j + 1], P[j] - nrm * R[j]]
                ax.add_patch(Polygon(quad, closed=True, fc=color, ec="none", alpha=alpha))
        for j in range(len(P)):
            ax.add_patch(Circle(P[j], R[j], fc=color, ec="none", alpha=alpha))
        ax.plot(P[:, 0], P[:, 1], color="#7a3b3b", lw=0.8, alpha=alpha)
    if targets:
        for t in airway.targets:
            x, y = t.point[hcoord] * 1e3, -t.point[2] * 1e3
            ax.plot(x, y, "o", color="tab:blue", ms=5, zorder=5)
            ax.annotate(t.name, (x, y), xytext=(4, 3), textcoords="offset points", fontsize=8, color="navy", zorder=6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_ylabel("-z (mm, superior up; z runs caudal)")
    ax.grid(alpha=0.3)


#: The two projections of the figures: (title, horizontal coordinate, its label).
VIEWS = (
    ("anterior view", 0, "x (mm, patient's left ->)"),
    ("view from the patient's left", 1, "y (mm, anterior ->)"),
)


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Render a matplotlib Figure to PNG and write it atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = Path(path)
    write_bytes_atomic(path, buf.getvalue())
    return path


def plot_airway(airway: Airway, path: str | os.PathLike[str], title: str | None = None, dpi: int = 110) -> Path:
    """Save a PNG of the tree (anterior and lateral views, superior up) with the labelled
    targets; written atomically.  Returns the path."""
    fig = new_figure((13, 8))
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.5, 1.0]})
    for ax, (vname, hcoord, xlabel) in zip(axes, VIEWS):
        draw_tree(ax, airway, hcoord)
        ax.plot(0, 0, marker="^", color="k", ms=8, zorder=6)
        ax.annotate("robot base", (0, 0), xytext=(6, 4), textcoords="offset points", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_title(vname)
    default = f"airway phantom, {len(airway.branches)} branches, {len(airway.targets)} targets"
    fig.suptitle(title or f"{default}, scale {airway.scale:g}x human")
    fig.tight_layout()
    return save_figure(fig, path, dpi)
