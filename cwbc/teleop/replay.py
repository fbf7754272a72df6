"""Read the logs of a session back: a ``cwbc run-robot`` log as figures and a summary, and a
``cwbc control`` log as arrays (:func:`load_control_log`; its figures:
:func:`cwbc.sim.teleop_report.replay_control`).  :func:`log_kind` tells them apart.

The log is JSON lines (see :class:`cwbc.hardware.link.RunLog`): a ``header`` event with the
robot description and the configuration, every frame sent (``tx``) and received (``rx``,
``bad``), one ``cycle`` event per control cycle (measured actuation ``q`` the controller used,
the reference tip ``ref`` at that time, controller time), ``stop`` and ``end``.  A log cut short
by a crash still loads: an incomplete last line is skipped and counted.

Figures (PNG): ``tip_error.png`` (tip error over time, mm, with the stop marked),
``actuation.png`` (every actuation entry: SET commands and STATE measurements),
(cycle times are the loop's schedule, ``t_cycle``; frame times are when they were written/read),
``tip_path.png`` (measured tip vs reference, top and side views), ``timing.png`` (cycle
period, controller time and ACK round trip distributions).  ``replay.json`` holds the
statistics recomputed from the log.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..hardware import protocol as P
from ..hardware.runner import measured_tip_stats, tip_error_stats
from ..io import write_json_atomic
from ..model import tip
from ..plotting import new_figure, save_png
from ..robot import RobotSpec
from .session import CYCLE_SERIES
from .session import LOG_KIND as CONTROL_LOG_KIND

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["RunLogData", "load_log", "replay", "LOG_KIND", "CONTROL_LOG_KIND", "log_kind", "load_control_log"]

#: ``kind`` field of a run-robot log header.
LOG_KIND = "run-robot"


@dataclass
class RunLogData:
    """A parsed run-robot log.  Per-cycle arrays: ``t (N,)`` s since the loop started,
    ``q (N, nq)`` measured actuation used, ``ref (N, 3)`` reference tip, ``ctrl_ms (N,)``.
    ``set_t (S,)`` / ``set_q (S, nq)``: every SET sent; ``state_t (M,)`` / ``state_q (M, nq)``:
    every STATE received (times on the same clock as ``t``)."""

    header: dict[str, Any]
    spec: RobotSpec
    t: np.ndarray
    q: np.ndarray
    ref: np.ndarray
    ctrl_ms: np.ndarray
    set_t: np.ndarray
    set_q: np.ndarray
    state_t: np.ndarray
    state_q: np.ndarray
    end: dict[str, Any] | None
    stop: dict[str, Any] | None
    n_bad_frames: int
    n_bad_lines: int
    rtt_ms: np.ndarray
    shape_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    shape_tip: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    events: list[dict[str, Any]] = field(default_factory=list)


def _unique_shapes(cycles: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cycle records that carry a SHAPE frame not seen in an earlier cycle."""
    out, last = [], None
    for r in cycles:
        if "shape_t" in r and r["shape_t"] != last:
            last = r["shape_t"]
            out.append(r)
    return out


def load_log(path: str | os.PathLike[str]) -> RunLogData:
    """Parse a run-robot log; ``ValueError`` if the file is not one."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise ValueError(f"log {path} does not exist") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file (is it a run-robot log?)") from None
    records: list[dict[str, Any]] = []
    n_bad_lines = 0
    for line in lines:
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            n_bad_lines += 1
            continue
        if isinstance(rec, dict):
            records.append(rec)
        else:
            n_bad_lines += 1
    header = next((r for r in records if r.get("event") == "header"), None)
    if header is None or header.get("kind") != LOG_KIND:
        raise ValueError(f"{path}: not a `cwbc run-robot` log (no header record with kind '{LOG_KIND}')")
    spec = RobotSpec.from_toml_string(header["robot_toml"], source=f"{path}: header robot_toml")
    t0 = next((r["t"] for r in records if r.get("event") == "start"), 0.0)
    cyc = [r for r in records if r.get("event") == "cycle"]
    nq = spec.nq
    set_t, set_q, st_t, st_q = [], [], [], []
    sent: dict[int, float] = {}
    rtts: list[float] = []
    n_bad = 0
    for r in records:
        if "tx" in r and r["tx"].startswith("SET,"):
            try:
                m = P.decode(r["tx"])
            except P.FrameError:
                continue
            if isinstance(m, P.Set) and len(m.values) == nq:
                set_t.append(r["t"] - t0)
                set_q.append(m.values)
                sent[m.seq] = r["t"]
        elif "rx" in r:
            try:
                m = P.decode(r["rx"])
            except P.FrameError:
                n_bad += 1
                continue
            if isinstance(m, P.State) and len(m.values) == nq:
                st_t.append(r["t"] - t0)
                st_q.append(m.values)
            elif isinstance(m, P.Ack) and isinstance(m.seq, int) and m.seq in sent:
                rtts.append((r["t"] - sent.pop(m.seq)) * 1e3)
        elif "bad" in r:
            n_bad += 1
    return RunLogData(
        header=header,
        spec=spec,
        t=np.array([r.get("t_cycle", r["t"] - t0) for r in cyc], dtype=float),
        q=np.array([r["q"] for r in cyc], dtype=float).reshape(-1, nq),
        ref=np.array([r["ref"] for r in cyc], dtype=float).reshape(-1, 3),
        ctrl_ms=np.array([r.get("ctrl_ms", np.nan) for r in cyc], dtype=float),
        set_t=np.array(set_t, dtype=float),
        set_q=np.array(set_q, dtype=float).reshape(-1, nq),
        state_t=np.array(st_t, dtype=float),
        state_q=np.array(st_q, dtype=float).reshape(-1, nq),
        end=next((r for r in records if r.get("event") == "end"), None),
        stop=next((r for r in records if r.get("event") == "stop"), None),
        n_bad_frames=n_bad,
        n_bad_lines=n_bad_lines,
        rtt_ms=np.array(rtts, dtype=float),
        shape_t=np.array([r["shape_t"] for r in _unique_shapes(cyc)], dtype=float),
        shape_tip=np.array([r["shape_tip"] for r in _unique_shapes(cyc)], dtype=float).reshape(-1, 3),
        events=[r for r in records if "event" in r and r["event"] not in ("cycle",)],
    )


def _ref_at(d: RunLogData, t: np.ndarray) -> np.ndarray:
    """The reference at times ``t``, interpolated from the per-cycle reference in the log."""
    return np.stack([np.interp(t, d.t, d.ref[:, j]) for j in range(3)], axis=-1)


def _stats(d: RunLogData) -> dict[str, Any]:
    settle = float(d.header.get("config", {}).get("settle_s", 2.0))
    out: dict[str, Any] = {
        "cycles": int(d.t.size),
        "duration_s": float(d.t[-1]) if d.t.size else 0.0,
        "sets_sent": int(d.set_t.size),
        "states_received": int(d.state_t.size),
        "bad_frames": d.n_bad_frames,
        "bad_log_lines": d.n_bad_lines,
        "stop": d.stop,
        "end": {k: v for k, v in (d.end or {}).items() if k != "summary"} or None,
        "complete": d.end is not None,
    }
    if d.t.size > 1:
        out["loop_rate_hz"] = float((d.t.size - 1) / (d.t[-1] - d.t[0])) if d.t[-1] > d.t[0] else 0.0
        out.update(tip_error_stats(d.spec, d.t, d.q, d.ref, settle))
        if d.shape_t.size:
            out.update(measured_tip_stats(d.shape_t, d.shape_tip, _ref_at(d, d.shape_t), settle))
    if d.rtt_ms.size:
        out["ack_rtt_ms"] = {"median": float(np.median(d.rtt_ms)), "p95": float(np.percentile(d.rtt_ms, 95))}
    if d.set_q.size:
        lo, hi = d.spec.q_min, d.spec.q_max
        out["sets_outside_limits"] = int(np.sum(np.any((d.set_q < lo) | (d.set_q > hi), axis=1)))
        if d.set_q.shape[0] > 1:
            out["max_set_step_m"] = float(np.abs(np.diff(d.set_q, axis=0)).max())
    return out


def log_kind(path: str | os.PathLike[str]) -> str | None:
    """``kind`` of the log's header record (first line that parses): :data:`LOG_KIND` for a
    run-robot log, :data:`CONTROL_LOG_KIND` for a ``cwbc control`` log; None if there is none."""
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(rec, dict) and rec.get("event") == "header":
                    return rec.get("kind")
    except (OSError, UnicodeDecodeError):
        return None
    return None


def replay(log_path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Figures and ``replay.json`` from a run-robot log into ``out_dir``; returns the statistics
    (with ``figures``: the PNG paths written).  ``ValueError`` for any other log (a ``cwbc
    control`` log: :func:`cwbc.sim.teleop_report.replay_control`)."""
    if log_kind(log_path) == CONTROL_LOG_KIND:
        raise ValueError(f"{log_path} is a `cwbc control` log: cwbc.sim.teleop_report.replay_control makes its figures")
    d = load_log(log_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stats = _stats(d)
    figs: list[str] = []
    stop_t = None
    if d.stop is not None:
        t0 = next((e["t"] for e in d.events if e.get("event") == "start"), 0.0)
        stop_t = d.stop["t"] - t0
    reason = d.stop.get("reason") if d.stop else "?"

    def save(fig: Figure, name: str) -> None:
        figs.append(str(save_png(fig, out / name, dpi=110)))

    title = f"{Path(log_path).name}: {d.spec.name}, stop {reason}"
    if d.t.size:
        tips = tip(d.spec, d.q)
        err = np.linalg.norm(tips - d.ref, axis=-1) * 1e3
        fig = new_figure((8, 3.5))
        ax = fig.subplots()
        ax.plot(d.t, err, lw=1, label="model tip of measured actuation")
        if d.shape_t.size:
            e_sh = np.linalg.norm(d.shape_tip - _ref_at(d, d.shape_t), axis=-1) * 1e3
            ax.plot(d.shape_t, e_sh, lw=1, label="measured tip (SHAPE frames)")
            ax.legend()
        ax.set_xlabel("time (s)")
        ax.set_ylabel("tip error (mm)")
        ax.set_yscale("log")
        if stop_t is not None:
            ax.axvline(stop_t, color="r", ls="--", label=f"STOP ({reason})")
            ax.legend()
        ax.set_title(title)
        ax.grid(alpha=0.3)
        save(fig, "tip_error.png")

        fig = new_figure((10, 4.5))
        ax1 = fig.add_subplot(1, 2, 1)
        ax1.plot(d.ref[:, 0] * 1e3, d.ref[:, 1] * 1e3, "k--", lw=1, label="reference")
        ax1.plot(tips[:, 0] * 1e3, tips[:, 1] * 1e3, lw=1, label="measured tip")
        ax1.set_xlabel("x (mm)")
        ax1.set_ylabel("y (mm)")
        ax1.set_aspect("equal")
        ax1.legend()
        ax1.set_title("top view")
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.plot(d.t, d.ref[:, 2] * 1e3, "k--", lw=1, label="reference z")
        ax2.plot(d.t, tips[:, 2] * 1e3, lw=1, label="measured z")
        ax2.set_xlabel("time (s)")
        ax2.set_ylabel("z (mm)")
        ax2.legend()
        ax2.set_title("height")
        fig.suptitle(title)
        save(fig, "tip_path.png")

    if d.set_q.size or d.state_q.size:
        nseg = d.spec.n_segments
        fig = new_figure((11, 2.2 * nseg))
        fig.set_layout_engine("constrained")
        axes = fig.subplots(nseg, 3, sharex=True, squeeze=False)
        labels = d.spec.q_labels()
        for j in range(d.spec.nq):
            ax = axes[j // 3][j % 3]
            if d.state_q.size:
                ax.plot(d.state_t, d.state_q[:, j] * 1e3, lw=1, label="STATE (measured)")
            if d.set_q.size:
                ax.step(d.set_t, d.set_q[:, j] * 1e3, where="post", lw=0.8, label="SET (command)")
            ax.axhline(d.spec.q_min[j] * 1e3, color="0.6", lw=0.6)
            ax.axhline(d.spec.q_max[j] * 1e3, color="0.6", lw=0.6)
            ax.set_ylabel(f"{labels[j]} (mm)")
            if stop_t is not None:
                ax.axvline(stop_t, color="r", ls="--", lw=0.8)
        axes[0][0].legend(fontsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        fig.suptitle(title + " (grey: limits)")
        save(fig, "actuation.png")

    if d.t.size > 1:
        fig = new_figure((12, 3.2))
        axes = fig.subplots(1, 3)
        axes[0].hist(np.diff(d.t) * 1e3, bins=50)
        axes[0].set_xlabel("cycle period (ms)")
        axes[1].hist(d.ctrl_ms[np.isfinite(d.ctrl_ms)], bins=50)
        axes[1].set_xlabel("controller time (ms)")
        if d.rtt_ms.size:
            axes[2].hist(d.rtt_ms, bins=50)
        axes[2].set_xlabel("SET -> ACK round trip (ms)")
        for ax in axes:
            ax.set_ylabel("cycles")
        fig.suptitle(f"{title}; loop rate {stats.get('loop_rate_hz', 0):.1f} Hz")
        save(fig, "timing.png")

    stats["figures"] = figs
    write_json_atomic(out / "replay.json", stats)
    return stats


# ----------------------------------------------------------------------------- control logs
def load_control_log(
    path: str | os.PathLike[str],
) -> tuple[dict[str, Any], RobotSpec, dict[str, np.ndarray], list[dict[str, Any]], dict[str, Any] | None]:
    """Parse a ``cwbc control`` log -> ``(header, spec, arrays, commands, end)``.  A truncated last
    line (a crash) is skipped.  ``ValueError`` if it is not a control log."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise ValueError(f"log {path} does not exist") from None
    recs = []
    for line in lines:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict):
            recs.append(r)
    header = next((r for r in recs if r.get("event") == "header"), None)
    if header is None or header.get("kind") != CONTROL_LOG_KIND:
        raise ValueError(f"{path}: not a `cwbc control` log (no header with kind '{CONTROL_LOG_KIND}')")
    spec = RobotSpec.from_toml_string(header["robot_toml"], source=f"{path}: header")
    cyc = [r for r in recs if r.get("event") == "cycle"]
    if not cyc:
        raise ValueError(f"{path}: the log has no control cycles")
    labels: list[str] = []
    for r in cyc:
        if r["modes"] not in labels:
            labels.append(r["modes"])
    a = {k: np.array([r[k] for r in cyc], dtype=float) for k in CYCLE_SERIES}
    if any(r.get("clearance") is not None for r in cyc):
        a["clearance"] = np.array([np.nan if r.get("clearance") is None else r["clearance"] for r in cyc], dtype=float)
    a["mode_index"] = np.array([labels.index(r["modes"]) for r in cyc])
    header["mode_labels"] = labels
    commands = [r for r in recs if r.get("event") == "command"]
    end = next((r for r in recs if r.get("event") == "end"), None)
    return header, spec, a, commands, end
