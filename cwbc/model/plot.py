"""Figures of backbone shapes (matplotlib, headless)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..plotting import new_figure, save_png
from ..robot import RobotSpec
from .kinematics import backbone

__all__ = ["plot_backbones"]


def plot_backbones(
    spec: RobotSpec,
    qs: ArrayLike,
    path: str | os.PathLike[str],
    labels: Sequence[str] | None = None,
    points_per_segment: int = 20,
    title: str | None = None,
) -> None:
    """Save a 3D figure and two side views (x-z, y-z) of the backbones of ``qs (n, nq)``.

    Segments alternate line styles so their boundaries are visible; units on the axes are mm.
    The PNG is written atomically.
    """
    import matplotlib

    qs = np.atleast_2d(spec.validate_q(qs, "qs"))
    pts = backbone(spec, qs, points_per_segment) * 1e3  # (n, m, 3) in mm
    base = np.zeros((qs.shape[0], 1, 3))
    pts = np.concatenate([base, pts], axis=1)
    labels = list(labels) if labels is not None else [f"q[{i}]" for i in range(qs.shape[0])]
    if len(labels) != qs.shape[0]:
        raise ValueError(f"labels must have {qs.shape[0]} entries, got {len(labels)}")
    fig = new_figure((13, 4.6))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    axxz = fig.add_subplot(1, 3, 2)
    axyz = fig.add_subplot(1, 3, 3)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    pps = points_per_segment
    for k, (p, lab) in enumerate(zip(pts, labels)):
        col = colors[k % len(colors)]
        for i in range(spec.n_segments):
            seg = p[i * pps : (i + 1) * pps + 1]
            ls = "-" if i % 2 == 0 else "--"
            kw = dict(color=col, ls=ls, lw=2.2, label=lab if i == 0 else None)
            ax3.plot(seg[:, 0], seg[:, 1], seg[:, 2], **kw)
            axxz.plot(seg[:, 0], seg[:, 2], **kw)
            axyz.plot(seg[:, 1], seg[:, 2], **kw)
        ax3.scatter(*p[-1], color=col, s=18)
    reach = spec.rest_length * 1e3 + 1e3 * sum(s.dl_limits[1] for s in spec.segments)
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    # equal scale on the three axes so curvature is not distorted
    lo3, hi3 = pts.reshape(-1, 3).min(axis=0), pts.reshape(-1, 3).max(axis=0)
    mid, half = 0.5 * (lo3 + hi3), max(0.5 * float((hi3 - lo3).max()), 10.0)
    ax3.set_xlim(mid[0] - half, mid[0] + half)
    ax3.set_ylim(mid[1] - half, mid[1] + half)
    ax3.set_zlim(mid[2] - half, mid[2] + half)
    ax3.set_box_aspect((1, 1, 1))
    for ax, name in ((axxz, "x"), (axyz, "y")):
        ax.set_xlabel(f"{name} (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="k", lw=3, alpha=0.4)
    axxz.set_title("side view x-z")
    axyz.set_title("side view y-z")
    ax3.legend(loc="upper left", fontsize=8)
    fig.suptitle(
        title or f"{spec.name}: {spec.n_segments} segments, max length {reach:.0f} mm (segments alternate - / --)"
    )
    fig.tight_layout()
    save_png(fig, path, dpi=110, tight=False)
