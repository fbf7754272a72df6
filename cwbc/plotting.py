"""Figure helpers for every module that writes a PNG: an off-screen matplotlib figure that does not
touch the process-wide backend (a notebook user keeps theirs), saved atomically."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import TYPE_CHECKING

from .io import write_bytes_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["new_figure", "save_png"]


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A ``matplotlib.figure.Figure`` on its own Agg canvas (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: str | os.PathLike[str], dpi: int = 110, tight: bool = True) -> Path:
    """Write ``fig`` as a PNG into ``path`` atomically; returns the path."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    write_bytes_atomic(path, buf.getvalue())
    return path
