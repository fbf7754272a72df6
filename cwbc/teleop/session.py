"""The live tele-operation loop behind ``cwbc control``: operator -> virtual robot and task
manager -> whole-body controller -> plant, at the control rate, logged for ``cwbc replay``.

One cycle ``k`` at ``t_k = k dt`` (the same order as the simulation runner):

1. the operator's commands due by ``t_k`` are applied: jogs and ``home`` to the virtual robot,
   mode / weight / bound changes to the task manager (validated, logged with their time);
2. the controller gets the plant's actuation and the virtual robot's *present* backbone and tip
   (nothing else of the operator's), with the task manager's weights and bounds in effect;
   its command is rate-limited and clipped by the task manager
   (:class:`~cwbc.control.task_manager.ManagedController`);
3. the command is applied to the plant for ``dt``; the virtual robot advances to ``t_{k+1}``;
   tip and shape errors are measured there.

Plants: any object with the plant protocol (``nominal``, ``cosserat``) via :func:`run_control`,
or a real robot (or the emulator) on a serial port via
:func:`cwbc.teleop.on_robot.run_control_on_robot`, which runs the same cycle inside the
hardware host loop (:func:`cwbc.hardware.runner.run_robot`: handshake, stale-telemetry
watchdog, command guard, STOP at the end).  Displays (:mod:`cwbc.teleop.display`) get the
session's state at ``display_period``.

Log (JSON lines, kind ``control``): ``header`` (robot TOML, configuration, operator, task
manager), ``command`` (every change with time, source, accepted / reason), ``cycle`` (t, q,
q_cmd, tip, tip_ref, backbone, shape_ref, modes, errors, clearance, controller ms), ``end``
(summary).  :func:`cwbc.teleop.replay.load_control_log` reads it back and
:func:`cwbc.sim.teleop_report.replay_control` turns it into figures and a GIF.  Hardware runs
write the hardware host's ``run-robot`` log, with the tele-operation commands as ``command``
events.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import bounded, validate_fields
from ..control import Change, Controller, ManagedController, Sphere, TaskManager
from ..geometry import ObstacleSet
from ..io import JsonLinesFile
from ..plant import Plant
from ..robot import RobotSpec
from .display import Display
from .operators import Operator
from .virtual import VirtualRobot

__all__ = ["LiveConfig", "LiveResult", "run_control", "LOG_KIND", "motion_report", "metrics_from_arrays"]

#: ``kind`` of a ``cwbc control`` log header.
LOG_KIND = "control"


@dataclass(frozen=True)
class LiveConfig:
    """Settings of a live session (SI units).

    dt : control period (s).  duration : session length (s); None = until the operator quits
    (keyboard ``q``, ``{"cmd": "quit"}``), or for a script until ``settle_after`` s after its
    last command.  realtime : pace cycles at ``dt`` on the wall clock (False: as fast as
    possible, for scripted studies and tests).  points_per_segment : backbone sampling of the
    virtual robot, the cost and the log.  obstacles : ((x, y, z), radius) spheres (m), static.
    display_period : seconds between refreshes of the text display.  max_duration : hard cap (s).
    """

    dt: float = bounded(0.05, gt=0, unit="s")
    duration: float | None = bounded(None, gt=0, optional=True, unit="s")
    realtime: bool = True
    points_per_segment: int = 10
    settle_after: float = bounded(2.0, gt=0, unit="s")
    obstacles: tuple[tuple[tuple[float, float, float], float], ...] = ()
    display_period: float = bounded(0.2, gt=0, unit="s")
    max_duration: float = bounded(3600.0, gt=0, unit="s")
    virtual_speed: float = bounded(0.02, gt=0)

    def __post_init__(self) -> None:
        validate_fields(self, "LiveConfig.")
        obs = []
        for o in self.obstacles:
            try:
                c, r = o
                c = tuple(float(v) for v in c)  # type: ignore[assignment]  # any 3 numbers; checked below
                r = float(r)
            except (TypeError, ValueError):
                raise ValueError(f"an obstacle is ((x, y, z), radius) in metres, got {o!r}") from None
            if len(c) != 3 or not (math.isfinite(r) and r > 0) or not all(map(math.isfinite, c)):
                raise ValueError(f"an obstacle is ((x, y, z), radius > 0) in metres, got {o!r}")
            obs.append((c, r))
        object.__setattr__(self, "obstacles", tuple(obs))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LiveResult:
    """A finished session: ``arrays`` (per cycle, SI), ``changes`` (the task manager's log),
    ``stats`` (summary), ``stop_reason`` (COMPLETED, QUIT, INTERRUPTED, or a hardware reason)."""

    arrays: dict[str, np.ndarray]
    changes: list[Change]
    stats: dict[str, Any]
    stop_reason: str = "COMPLETED"
    exit_code: int = 0
    log_path: Path | None = None


#: The numeric series every control cycle logs (``cycle`` events) and :func:`cwbc.teleop.replay` reads back.
CYCLE_SERIES = (
    "t",
    "q",
    "q_cmd",
    "tip",
    "tip_ref",
    "backbone",
    "shape_ref",
    "q_virtual",
    "tip_error",
    "shape_error",
    "ctrl_ms",
)


class _Log(JsonLinesFile):
    """The session's JSON-lines event log (arrays rounded to 1e-9)."""

    def event(self, name: str, **data: Any) -> None:
        if self.is_open:
            self.write_line(json.dumps({"event": name, **data}, separators=(",", ":"), default=_json_default))


def _json_default(o: object) -> Any:
    if isinstance(o, np.ndarray):
        return np.round(o, 9).tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _clearance(bb: np.ndarray, obstacles: ObstacleSet | None) -> float | None:
    """The body's clearance from the spheres, by the controller's own distance (None without any)."""
    return None if obstacles is None else float(obstacles.min_distance(bb))


class _Session:
    """The per-cycle logic shared by the simulated and the hardware loop."""

    def __init__(
        self,
        spec: RobotSpec,
        operator: Operator,
        controller: Controller,
        manager: TaskManager,
        config: LiveConfig,
        log: _Log,
        display: Display | Sequence[Display] | None,
        plant_name: str,
    ) -> None:
        self.spec, self.op, self.cfg, self.log = spec, operator, config, log
        # a list or tuple of displays, or one
        self.displays: list[Display] = (
            [] if display is None else list(display) if isinstance(display, (list, tuple)) else [display]  # type: ignore[list-item]
        )
        self.manager = manager
        self.managed = ManagedController(controller, manager)
        self.virtual = VirtualRobot(spec, speed=config.virtual_speed)
        self.pps = config.points_per_segment
        self.obstacles = None
        if config.obstacles:
            self.obstacles = [Sphere(list(c), r) for c, r in config.obstacles]
        self._obstacle_set = None
        if config.obstacles:
            self._obstacle_set = ObstacleSet(
                sphere_centers=[c for c, _ in config.obstacles], sphere_radii=[r for _, r in config.obstacles]
            )
        self.quit = False
        self.rec: dict[str, list[np.ndarray]] = {k: [] for k in (*CYCLE_SERIES, "q_raw", "clearance", "mode_index")}
        self.mode_labels: list[str] = []
        self.last_text = ""
        self._last_display = -math.inf
        self._t_wall0 = time.perf_counter()
        self._k = 0
        manager.on_change = self._on_change
        log.event(
            "header",
            kind=LOG_KIND,
            version=1,
            robot_toml=spec.to_toml_string(),
            config=config.to_dict(),
            plant=plant_name,
            operator=getattr(operator, "name", type(operator).__name__),
            controller=type(controller).__name__,
            controller_config=_cfg_dict(controller),
            task_manager=manager.describe(),
            points_per_segment=self.pps,
        )

    def _on_change(self, ch: Change) -> None:
        self.log.event("command", **ch.to_dict())
        self.last_text = f"{ch.text} ({'accepted' if ch.accepted else 'rejected: ' + ch.reason})"

    def commands(self, t: float, q: np.ndarray) -> None:
        for cmd in self.op.poll(t):
            if cmd.action == "quit":
                self.quit = True
                self.manager.submit(cmd, t, q)
            elif cmd.action in ("jog", "home"):
                try:
                    self.virtual.apply(cmd)
                    self.manager.history.append(
                        Change(t, cmd.text, cmd.source, True, "", self.manager.modes, "virtual")
                    )
                    self._on_change(self.manager.history[-1])
                except ValueError as exc:
                    ch = Change(t, cmd.text, cmd.source, False, str(exc), self.manager.modes, "virtual")
                    self.manager.history.append(ch)
                    self._on_change(ch)
            else:
                self.manager.submit(cmd, t, q)
        take = getattr(self.op, "take_errors", None)
        if take is not None:
            for line, msg in take():
                ch = Change(t, f"stdin line {line}", "stdin", False, msg, self.manager.modes)
                self.manager.history.append(ch)
                self._on_change(ch)

    def control(self, t: float, q: np.ndarray) -> np.ndarray:
        """Steps 1-2 of the cycle: commands, then the managed controller on the virtual shape."""
        self.commands(t, q)
        x_v = self.virtual.backbone(self.pps)
        tc = time.perf_counter()
        u = self.managed.step(q, x_v[-1], shape_ref=x_v, obstacles=self.obstacles)
        self._ctrl_ms = (time.perf_counter() - tc) * 1e3
        return u

    def record(self, t_next: float, q: np.ndarray, u: np.ndarray, bb: np.ndarray) -> None:
        """Step 3: advance the virtual robot, measure, log, display."""
        self.virtual.advance(self.cfg.dt)
        x_v = self.virtual.backbone(self.pps)
        e_tip = float(np.linalg.norm(bb[-1] - x_v[-1]))
        e_sh = float(np.linalg.norm(bb - x_v, axis=-1).mean())
        clr = _clearance(bb, self._obstacle_set)
        label = self.manager.mode_label
        if label not in self.mode_labels:
            self.mode_labels.append(label)
        r = self.rec
        for key, val in (
            ("t", t_next),
            ("q", q),
            ("q_cmd", u),
            ("q_raw", self.managed.last_raw),
            ("tip", bb[-1]),
            ("tip_ref", x_v[-1]),
            ("backbone", bb),
            ("shape_ref", x_v),
            ("q_virtual", self.virtual.q),
            ("tip_error", e_tip),
            ("shape_error", e_sh),
            ("clearance", math.nan if clr is None else clr),
            ("ctrl_ms", self._ctrl_ms),
            ("mode_index", self.mode_labels.index(label)),
        ):
            r[key].append(np.array(val, dtype=float, copy=True))
        self.log.event(
            "cycle",
            t=round(t_next, 6),
            k=self._k,
            q=q,
            q_cmd=u,
            tip=bb[-1],
            tip_ref=x_v[-1],
            backbone=bb,
            shape_ref=x_v,
            q_virtual=self.virtual.q,
            modes=label,
            tip_error=round(e_tip, 9),
            shape_error=round(e_sh, 9),
            clearance=None if clr is None else round(clr, 9),
            ctrl_ms=round(self._ctrl_ms, 4),
        )
        self._k += 1
        if self.displays and t_next - self._last_display >= self.cfg.display_period - 1e-9:
            self._last_display = t_next
            wall = time.perf_counter() - self._t_wall0
            state = {
                "t": t_next,
                "rate_hz": self._k / wall if wall > 0 else 0.0,
                "ctrl_ms": self._ctrl_ms,
                "mode": label,
                "transition": self.manager.in_transition,
                "tip_error": e_tip,
                "shape_error": e_sh,
                "clearance": clr,
                "q_virtual": self.virtual.q,
                "segment": getattr(self.op, "segment", 0),
                "last": self.last_text,
                "backbone": bb,
                "shape_ref": x_v,
            }
            for d in self.displays:
                d.show(state)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.array(v) for k, v in self.rec.items()}
        if not self.cfg.obstacles:
            out.pop("clearance")
        return out

    def stats(self, wall: float) -> dict[str, Any]:
        a = self.arrays()
        n = int(a["t"].size)
        s: dict[str, Any] = {
            "cycles": n,
            "wall_s": wall,
            "loop_rate_hz": n / wall if wall > 0 else None,
            "changes": len(self.manager.history),
            "rejected": sum(1 for c in self.manager.history if not c.accepted),
            "modes_used": self.mode_labels,
        }
        if n:
            s.update(metrics_from_arrays(a, self.spec, self.manager.max_step))
        return s


def metrics_from_arrays(a: dict[str, np.ndarray], spec: RobotSpec, max_step: float | None = None) -> dict[str, Any]:
    """Summary metrics of a session's arrays (SI): final / mean tip and shape error, clearance,
    controller time, largest command step and commands outside the limits."""
    s: dict[str, Any] = {
        "duration_s": float(a["t"][-1]),
        "final_tip_error_m": float(a["tip_error"][-1]),
        "final_shape_error_m": float(a["shape_error"][-1]),
        "tip_mean_m": float(a["tip_error"].mean()),
        "shape_mean_m": float(a["shape_error"].mean()),
        "tip_max_m": float(a["tip_error"].max()),
        "controller_ms_median": float(np.median(a["ctrl_ms"])),
        "controller_ms_p95": float(np.percentile(a["ctrl_ms"], 95)),
    }
    qc = a["q_cmd"]
    s["max_command_step_m"] = float(np.abs(np.diff(qc, axis=0)).max()) if qc.shape[0] > 1 else 0.0
    s["commands_outside_limits"] = int(np.sum(np.any((qc < spec.q_min - 1e-12) | (qc > spec.q_max + 1e-12), axis=1)))
    if max_step is not None:
        s["rate_limit_per_step_m"] = float(max_step)
    if "clearance" in a:
        s["min_clearance_m"] = float(np.nanmin(a["clearance"]))
    return s


def _cfg_dict(controller: object) -> dict[str, Any] | None:
    cfg = getattr(controller, "config", None)
    if cfg is not None and hasattr(cfg, "to_dict"):
        d: dict[str, Any] = cfg.to_dict()
        return d
    return None


def _duration(config: LiveConfig, operator: Operator) -> float:
    if config.duration is not None:
        return float(config.duration)
    last = getattr(operator, "last_time", None)
    if last is not None:  # a script: run until settled after its last command
        return min(float(last) + config.settle_after, config.max_duration)
    return config.max_duration


def run_control(
    spec: RobotSpec,
    plant: Plant,
    operator: Operator,
    controller: Controller,
    manager: TaskManager,
    config: LiveConfig = LiveConfig(),
    log_path: str | os.PathLike[str] | None = None,
    display: Display | Sequence[Display] | None = None,
    plant_name: str = "nominal",
) -> LiveResult:
    """Run a live session on a simulated plant (see the module docstring); returns a
    :class:`LiveResult`.  Ctrl-C ends it cleanly (``INTERRUPTED``, log written)."""
    if abs(manager.dt - config.dt) > 1e-12:
        raise ValueError(f"the task manager's dt = {manager.dt} s differs from the loop's dt = {config.dt} s")
    log = _Log(log_path)
    sess = _Session(spec, operator, controller, manager, config, log, display, plant_name)
    duration = _duration(config, operator)
    n = int(round(duration / config.dt))
    plant.reset(spec.zero())
    q = spec.zero()
    reason = "COMPLETED"
    t0 = time.perf_counter()
    try:
        for k in range(n):
            t = k * config.dt
            if config.realtime:
                wait = t0 + t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            u = sess.control(t, q)
            if sess.quit:
                reason = "QUIT"
                break
            q = np.asarray(plant.apply(u, config.dt), dtype=float)
            bb = np.asarray(plant.backbone(config.points_per_segment), dtype=float)
            sess.record(t + config.dt, q, u, bb)
    except KeyboardInterrupt:
        reason = "INTERRUPTED"
    finally:
        wall = time.perf_counter() - t0
        stats = sess.stats(wall)
        stats["stop_reason"] = reason
        log.event("end", stop_reason=reason, summary=stats, changes=[c.to_dict() for c in manager.history])
        log.close()
        close = getattr(operator, "close", None)
        if close is not None:
            close()
    return LiveResult(
        sess.arrays(),
        list(manager.history),
        stats,
        reason,
        0 if reason in ("COMPLETED", "QUIT") else 130,
        None if log_path is None else Path(log_path),
    )


# ----------------------------------------------------------------------------- per-motion report
def motion_report(
    arrays: dict[str, np.ndarray], changes: Sequence[Change | Mapping[str, Any]], threshold: float = 1e-3
) -> list[dict[str, Any]]:
    """Split a session at its virtual-robot commands (jog/home) and report each motion: start
    time, the command, the modes in effect, ``time_to_target_s`` (time from the command until
    the tip error stays <= ``threshold`` m up to the next motion; None if never), the largest
    tip and shape error and, with obstacles, the smallest clearance in the window (m).
    Commands within 50 ms of each other count as one motion."""
    recs = [c.to_dict() if hasattr(c, "to_dict") else dict(c) for c in changes]
    moves = [c for c in recs if c.get("kind") == "virtual" and c.get("accepted")]
    starts: list[tuple[float, list[str], list[str]]] = []
    for c in moves:
        if starts and c["t"] - starts[-1][0] < 0.05 + 1e-9:
            starts[-1][1].append(c["text"])
        else:
            starts.append((float(c["t"]), [c["text"]], c.get("modes", ["balanced"])))
    t = arrays["t"]
    out = []
    for i, (t0, texts, modes) in enumerate(starts):
        t1 = starts[i + 1][0] if i + 1 < len(starts) else math.inf
        m = (t > t0 + 1e-9) & (t <= t1 + 1e-9)
        if not m.any():
            continue
        e = arrays["tip_error"][m]
        above = np.flatnonzero(e > threshold)
        if above.size == 0:
            ttt: float | None = float(t[m][0] - t0)
        elif above[-1] == e.size - 1:
            ttt = None
        else:
            ttt = float(t[m][above[-1] + 1] - t0)
        rec = {
            "t_s": t0,
            "commands": texts,
            "modes": "+".join(modes),
            "time_to_target_s": ttt,
            "tip_error_max_m": float(e.max()),
            "shape_error_max_m": float(arrays["shape_error"][m].max()),
        }
        if "clearance" in arrays:
            rec["min_clearance_m"] = float(np.nanmin(arrays["clearance"][m]))
        out.append(rec)
    return out
