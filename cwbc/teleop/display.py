"""Displays of a live session (:mod:`cwbc.teleop.session`): every ``display_period`` seconds the
session calls ``show(state)`` with a dict of the present cycle (``t`` s, ``rate_hz``,
``ctrl_ms``, ``mode``, ``transition``, ``tip_error`` / ``shape_error`` / ``clearance`` m,
``q_virtual (nq,)``, ``segment``, ``last`` command text, ``backbone (m, 3)``, ``shape_ref (m, 3)``).

* :class:`TextDisplay` -- the session's terminal panel (its user interface: it writes to the
  stream it is given);
* :class:`LiveView` -- a 3D matplotlib window with both robots and the obstacles.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Any, Protocol, TextIO

import numpy as np

__all__ = ["Display", "TextDisplay", "LiveView"]


class Display(Protocol):
    """What a live session shows its state on (the module docstring lists the keys of ``s``)."""

    def show(self, s: dict[str, Any]) -> None: ...


class TextDisplay:
    """A live text panel: tip and shape error, active mode, clearance, loop rate, the last
    command.  On a terminal it redraws in place (ANSI); otherwise it prints one line per refresh."""

    HELP = (
        "keys: 1-9 segment | w/s a/d bend | r/f extend | h home | c clearance | v advance | "
        "X/Y/Z directional | F/S free/stiff | b balanced | q quit"
    )

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = sys.stdout if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._first = True

    def show(self, s: dict[str, Any]) -> None:
        mode = s["mode"] + (" (changing)" if s.get("transition") else "")
        clr = "" if s.get("clearance") is None else f"  min clearance {s['clearance'] * 1e3:6.1f} mm"
        lines = [
            f"cwbc control  t = {s['t']:7.2f} s  rate {s['rate_hz']:5.1f} Hz  controller {s['ctrl_ms']:5.2f} ms",
            f"mode: {mode}",
            f"tip error {s['tip_error'] * 1e3:7.2f} mm  shape error {s['shape_error'] * 1e3:7.2f} mm{clr}",
            "virtual q [mm]: " + " ".join(f"{v * 1e3:+5.1f}" for v in s["q_virtual"]),
            f"segment {s.get('segment', 0) + 1} selected   last: {s.get('last', '')}",
        ]
        if self.tty:
            out = (
                ("\x1b[H\x1b[2J" if self._first else "\x1b[H")
                + "\n".join(l + "\x1b[K" for l in lines)
                + "\n"
                + self.HELP
                + "\x1b[K\n"
            )
            self._first = False
        else:
            out = f"t={s['t']:.2f}s mode={s['mode']} tip={s['tip_error'] * 1e3:.2f}mm shape={s['shape_error'] * 1e3:.2f}mm\n"
        self.stream.write(out)
        self.stream.flush()


class LiveView:
    """A live 3D view (matplotlib window): the virtual robot's backbone (green, dashed), the
    controlled robot's (blue), the obstacles.  Needs a display: ``ValueError`` without one
    (``require_display=False`` draws off-screen, for tests).  ``show`` has the display protocol."""

    def __init__(
        self, obstacles: Sequence[tuple[tuple[float, float, float], float]] = (), require_display: bool = True
    ) -> None:
        if (
            require_display
            and sys.platform.startswith("linux")
            and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        ):
            raise ValueError("the live 3D view needs a display (DISPLAY is not set); run without --view")
        import matplotlib.pyplot as plt  # an interactive window: pyplot and the user's backend

        self.plt = plt
        if require_display:
            plt.ion()
        self.fig = plt.figure("cwbc control", figsize=(5, 5))
        self.ax = self.fig.add_subplot(1, 1, 1, projection="3d")
        mm = 1e3
        for c, r in obstacles:
            u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
            self.ax.plot_surface(
                (c[0] + r * np.cos(u) * np.sin(v)) * mm,
                (c[1] + r * np.sin(u) * np.sin(v)) * mm,
                (c[2] + r * np.cos(v)) * mm,
                color="m",
                alpha=0.3,
                lw=0,
            )
        (self.virtual,) = self.ax.plot([], [], [], "g--", lw=2, label="virtual robot")
        (self.body,) = self.ax.plot([], [], [], color="tab:blue", lw=3, label="robot")
        self.ax.set_xlim(-90, 90)
        self.ax.set_ylim(-90, 90)
        self.ax.set_zlim(0, 180)
        self.ax.set_xlabel("x [mm]")
        self.ax.set_ylabel("y [mm]")
        self.ax.set_zlabel("z [mm]")
        self.ax.legend(loc="upper left", fontsize=7)
        self.frames = 0

    def show(self, s: dict[str, Any]) -> None:
        for line, pts in ((self.virtual, s["shape_ref"]), (self.body, s["backbone"])):
            p = np.vstack([np.zeros((1, 3)), pts]) * 1e3
            line.set_data(p[:, 0], p[:, 1])
            line.set_3d_properties(p[:, 2])
        self.ax.set_title(f"t = {s['t']:.1f} s  mode {s['mode']}  tip {s['tip_error'] * 1e3:.1f} mm", fontsize=8)
        self.fig.canvas.draw_idle()
        self.fig.canvas.flush_events()
        self.frames += 1

    def close(self) -> None:
        self.plt.close(self.fig)
