"""Tele-operated shape tracking (Kasaei et al. 2025, "Tele-operated shape tracking").

A *virtual robot* -- the nominal model of the same robot -- is driven by an operator: each
jog command moves one actuation entry of its *target* by a jog step (0.5 mm of cable for a
bend, 1 mm for an extension), and its actuation follows the target at a limited speed
(``speed``, default 0.02 m/s per entry), so its shape changes smoothly as a key is held.
The controlled robot (any plant) tracks the virtual robot's tip **and** backbone.  The
controller sees only the virtual robot's shape at the present time (the simulation runner's
``preview=False``: the current backbone and tip, held over the horizon) -- never the operator's
commands, never the future.

Metrics per trial (besides the runner's tip and shape errors):

* ``final_tip_error_m`` / ``final_shape_error_m``: at the last sample (the operator model is
  idle for its last ``hold_end`` seconds), ``tip_mean_m`` / ``shape_mean_m`` over the run.
* command complexity ``C`` of the commanded shape sequence ``X_k (m, 3)``, ``k = 0..N`` at the
  control period, tip ``p_k``, robot rest length ``L``:

      C = 1 + Lambda + Theta + Kappa + Rho
      Lambda = sum_k |p_{k+1} - p_k| / L              tip path length, in robot lengths
      Theta  = sum_k angle(v_k, v_{k+1}) / pi          total turning of the tip path (half
                                                        turns; steps where the tip moves
                                                        > 1 mm/s)
      Kappa  = sum_k mean_j angle(t_{k,j}, t_{k+1,j}) / pi
                                                        rotation of the backbone tangents
                                                        t_j (chords between backbone points,
                                                        from the base) -- shape change
      Rho    = rms_k |v_k| * (1 s) / L                 rate: rms tip speed, robot lengths/s

  Lambda and Kappa are geometric (how far and how much the shape moves), Theta measures
  abruptness (direction changes), Rho the temporal demand.  The leading 1 keeps C >= 1 (an
  idle operator has C = 1).
* efficiency (the paper's ``eta = 1 / (E C)``): ``eta_tip`` with E the final tip error,
  ``eta_shape`` with the final shape error, and ``eta`` with E their mean; E is floored at
  :data:`ERROR_RESOLUTION` (0.1 mm): below it an error is beneath any realistic shape-sensing
  resolution and the efficiency is not credited for it.  Units 1/m.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..control.task_manager import Command
from ..model import backbone as model_backbone
from ..model import tip as model_tip
from ..robot import RobotSpec
from .operators import RandomOperator, RandomOperatorModel, ScriptOperator
from .references import Reference
from .scenarios import TrialSetup

__all__ = [
    "VirtualRobot",
    "VirtualTrajectory",
    "virtual_trajectory",
    "command_complexity",
    "teleop_metrics",
    "teleop_trial",
    "teleop_report",
    "efficiency_figure",
    "ERROR_RESOLUTION",
    "TELEOP_DURATION",
    "COMPLEXITY_DEFINITION",
]

#: Floor of the error E in the efficiency eta = 1 / (E C) (m).
ERROR_RESOLUTION = 1e-4
#: Default trial length (s).
TELEOP_DURATION = 10.0
#: Speed below which the tip path's turning is not counted in Theta (m/s).
_TURN_MIN_SPEED = 1e-3

COMPLEXITY_DEFINITION = (
    "C = 1 + Lambda + Theta + Kappa + Rho over the virtual robot's backbone sequence at the control period: "
    "Lambda = tip path length / L; Theta = total turning angle of the tip path / pi (steps with tip speed > 1 mm/s); "
    "Kappa = sum over steps of the mean rotation angle of the backbone chord directions / pi; "
    "Rho = rms tip speed * 1 s / L; L = the robot's rest length"
)


class VirtualRobot:
    """The operator's virtual robot (the nominal model).

    ``apply(cmd)`` handles ``jog`` (the target entry ``3 segment + axis`` moves by ``steps``
    jog steps, clipped to the limits) and ``home`` (target = straight robot); ``advance(dt)``
    moves the actuation toward the target at ``speed`` m/s per entry.  ``q``, ``target`` (nq,).
    """

    def __init__(self, spec: RobotSpec, speed: float = 0.02, jog_c: float = 5e-4, jog_dl: float = 1e-3,
                 q0: Any = None) -> None:
        for name, v in (("speed", speed), ("jog_c", jog_c), ("jog_dl", jog_dl)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"VirtualRobot {name} must be a positive number (m or m/s), got {v!r}")
        self.spec = spec
        self.speed = float(speed)
        self.jog = np.tile([jog_dl, jog_c, jog_c], spec.n_segments)
        self.q = spec.zero() if q0 is None else spec.check(q0, "q0").astype(float).copy()
        self.target = self.q.copy()

    def apply(self, cmd: Command) -> bool:
        """Apply a jog/home command; returns True when it was one (others are ignored)."""
        if cmd.action == "jog":
            if not 0 <= cmd.segment < self.spec.n_segments:
                raise ValueError(f"jog segment {cmd.segment + 1} does not exist (1..{self.spec.n_segments})")
            j = 3 * cmd.segment + cmd.axis
            self.target[j] = float(np.clip(self.target[j] + cmd.steps * self.jog[j], self.spec.q_min[j], self.spec.q_max[j]))
            return True
        if cmd.action == "home":
            self.target = self.spec.zero()
            return True
        return False

    def advance(self, dt: float) -> np.ndarray:
        step = self.speed * float(dt)
        self.q = self.q + np.clip(self.target - self.q, -step, step)
        return self.q.copy()

    def backbone(self, points_per_segment: int = 10) -> np.ndarray:
        return model_backbone(self.spec, self.q, points_per_segment)

    def tip(self) -> np.ndarray:
        return model_tip(self.spec, self.q)


@dataclass(frozen=True)
class VirtualTrajectory(Reference):
    """The virtual robot's actuation over time, ``times (K,)``, ``q (K, nq)``, linearly
    interpolated (held after the end).  A tip :class:`~cwbc.sim.references.Reference` and a
    time-varying shape reference (``backbones``) for the simulation runner."""

    spec: RobotSpec = field(repr=False, default=None)  # type: ignore[assignment]
    times: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    q: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    name: str = "teleop"
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:  # type: ignore[override]
        return float(self.times[-1])

    def q_at(self, t: Any) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        out = np.stack([np.interp(flat, self.times, self.q[:, j]) for j in range(self.q.shape[1])], axis=-1)
        return out.reshape(t.shape + (self.q.shape[1],))

    def positions(self, t: Any) -> np.ndarray:
        return model_tip(self.spec, self.q_at(t))

    def backbones(self, spec: RobotSpec, t: Any, points_per_segment: int) -> np.ndarray:
        """Virtual backbone at times ``t (n,)`` -> ``(n, m, 3)``."""
        return model_backbone(spec, self.q_at(t), points_per_segment)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "duration": self.duration, **dict(self.params)}


def virtual_trajectory(spec: RobotSpec, commands: Sequence[tuple[float, Command]], duration: float,
                       dt: float = 0.01, robot: VirtualRobot | None = None, params: Mapping[str, Any] | None = None) -> VirtualTrajectory:
    """Run timed commands through a :class:`VirtualRobot` at step ``dt`` (s) for ``duration`` s.
    A command at time t acts from the first step at or after t; task-manager commands are
    ignored here (the virtual robot does not see them)."""
    vr = VirtualRobot(spec) if robot is None else robot
    n = int(math.ceil(duration / dt))
    times = dt * np.arange(n + 1)
    qs = np.empty((n + 1, spec.nq))
    qs[0] = vr.q
    items = sorted(commands, key=lambda x: x[0])
    i = 0
    for k in range(n):
        while i < len(items) and items[i][0] <= times[k] + 1e-9:
            vr.apply(items[i][1])
            i += 1
        qs[k + 1] = vr.advance(dt)
    return VirtualTrajectory(spec=spec, times=times, q=qs, params=dict(params or {}))


# ----------------------------------------------------------------------------- metrics
def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    c = np.einsum("...i,...i->...", a, b) / np.maximum(na * nb, 1e-300)
    return np.arccos(np.clip(c, -1.0, 1.0))


def command_complexity(shape_seq: Any, dt: float, length: float) -> dict[str, float]:
    """The command complexity of a commanded backbone sequence ``shape_seq (N, m, 3)`` sampled
    every ``dt`` s, for a robot of rest length ``length`` m (module docstring).  Returns
    ``C`` and its terms ``Lambda, Theta, Kappa, Rho``."""
    X = np.asarray(shape_seq, dtype=float)
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[0] < 2:
        raise ValueError(f"shape_seq must have shape (N >= 2, m, 3), got {X.shape}")
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(length) and length > 0):
        raise ValueError(f"dt and length must be positive, got dt = {dt}, length = {length}")
    p = X[:, -1]
    v = np.diff(p, axis=0) / dt  # (N-1, 3)
    speed = np.linalg.norm(v, axis=-1)
    lam = float(speed.sum() * dt / length)
    moving = (speed[:-1] > _TURN_MIN_SPEED) & (speed[1:] > _TURN_MIN_SPEED)
    theta = float(_angles(v[:-1], v[1:])[moving].sum() / math.pi) if moving.any() else 0.0
    chords = np.diff(np.concatenate([np.zeros((X.shape[0], 1, 3)), X], axis=1), axis=1)  # (N, m, 3)
    kappa = float(_angles(chords[:-1], chords[1:]).mean(axis=-1).sum() / math.pi)
    rho = float(math.sqrt(float(np.mean(speed**2))) * 1.0 / length)
    return {"C": 1.0 + lam + theta + kappa + rho, "Lambda": lam, "Theta": theta, "Kappa": kappa, "Rho": rho}


def teleop_metrics(arrays: Mapping[str, np.ndarray], metrics: Mapping[str, float], length: float) -> dict[str, float]:
    """Per-trial complexity and efficiency from a trial's arrays (``shape_ref (N, m, 3)``, ``dt``)
    and its metrics (final tip and shape error)."""
    cx = command_complexity(arrays["shape_ref"], float(arrays["dt"]), length)
    e_tip = float(metrics["final_tip_error_m"])
    e_sh = float(metrics["final_shape_error_m"])
    C = cx["C"]
    out = {f"complexity_{k}": v for k, v in cx.items() if k != "C"}
    out["complexity_C"] = C
    out["eta_tip"] = 1.0 / (max(e_tip, ERROR_RESOLUTION) * C)
    out["eta_shape"] = 1.0 / (max(e_sh, ERROR_RESOLUTION) * C)
    out["eta"] = 1.0 / (max(0.5 * (e_tip + e_sh), ERROR_RESOLUTION) * C)
    return out


def teleop_trial(spec: RobotSpec, rng: np.random.Generator, duration: float = TELEOP_DURATION,
                 model: RandomOperatorModel = RandomOperatorModel(), script: str | None = None) -> TrialSetup:
    """One tele-operation trial: a random operator (or a ``script`` text) drives the virtual
    robot; the trial's reference is its tip and backbone, seen only at the present time."""
    if script is not None:
        op: Any = ScriptOperator(text=script)
        params: dict[str, Any] = {"operator": "script"}
    else:
        op = RandomOperator(spec, rng, duration, model)
        params = {"operator": "random", **op.params}
    params["n_commands"] = len(op.items)
    params["script"] = "".join(f"{t:.3f} {c.describe()}\n" for t, c in op.items)
    vr = VirtualRobot(spec, jog_c=model.jog_c, jog_dl=model.jog_dl)
    traj = virtual_trajectory(spec, op.items, duration + 1.0, robot=vr, params={"operator": params["operator"]})
    return TrialSetup(
        scenario="teleop", reference=traj, q0=spec.zero(), duration=duration, params=params, kind="teleop",
        shape_reference=traj, preview=False,
        metrics_hook=functools.partial(teleop_metrics, length=float(sum(s.l0 for s in spec.segments))),
    )


# ----------------------------------------------------------------------------- report
def efficiency_figure(trials: Sequence[Any], path: str | Path) -> Path:
    """Bar figure of the efficiency eta per trial (like the paper's), with E and C per bar."""
    from .plots import _figure, _save_png

    eta = np.array([r.metrics["eta"] for r in trials])
    C = np.array([r.metrics["complexity_C"] for r in trials])
    et = np.array([r.metrics["final_tip_error_m"] for r in trials]) * 1e3
    es = np.array([r.metrics["final_shape_error_m"] for r in trials]) * 1e3
    fig = _figure((max(5.0, 0.7 * len(trials) + 2), 3.8))
    ax = fig.add_subplot(1, 1, 1)
    idx = np.arange(len(trials))
    ax.bar(idx, eta, color="tab:green", alpha=0.8)
    for i in idx:
        ax.text(i, eta[i], f"C={C[i]:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(idx, [str(r.index) for r in trials])
    ax.set_xlabel("trial")
    ax.set_ylabel("efficiency eta = 1 / (E C)  [1/m]")
    ax.set_title(
        f"tele-operation: final tip {et.mean():.2f} mm, shape {es.mean():.2f} mm (mean); "
        f"max/min eta = {eta.max() / eta.min():.1f}", fontsize=9,
    )
    ax.grid(axis="y", alpha=0.3)
    return _save_png(fig, Path(path))


def teleop_report(trials: Sequence[Any], summary: dict[str, Any], out: Path | None) -> list[Path]:
    """Scenario hook of the runner: adds the efficiency and its definitions to the summary and,
    with ``out``, writes ``efficiency.png``."""
    eta = [float(r.metrics["eta"]) for r in trials]
    summary.setdefault("definitions", {}).update({
        "complexity_C": COMPLEXITY_DEFINITION,
        "eta": (f"efficiency 1 / (E C), 1/m, with E = mean of the final tip and shape errors, floored at "
                f"{ERROR_RESOLUTION} m (eta_tip, eta_shape: E = the final tip / shape error)"),
        "final_tip_error_m / final_shape_error_m": "at the last sample; the operator model is idle for its last 1.5 s",
        "teleop reference": "the controller sees only the virtual robot's present backbone and tip, held over its horizon",
    })
    summary["eta"] = {
        "per_trial": eta,
        "mean": float(np.mean(eta)),
        "std": float(np.std(eta)),
        "max_over_min": float(max(eta) / min(eta)) if min(eta) > 0 else None,
    }
    if out is None:
        return []
    out.mkdir(parents=True, exist_ok=True)
    return [efficiency_figure(trials, out / "efficiency.png")]
