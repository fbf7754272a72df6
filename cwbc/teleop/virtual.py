"""The operator's virtual robot: the nominal model of the same robot, driven by jog commands.

In tele-operated shape tracking (Kasaei et al. 2025) an operator drives a *virtual robot*: each
jog command moves one actuation entry of its *target* by a jog step (0.5 mm of cable for a
bend, 1 mm for an extension), and its actuation follows the target at a limited speed
(``speed``, default 0.02 m/s per entry), so its shape changes smoothly as a key is held.
The controlled robot (any plant) tracks the virtual robot's tip **and** backbone; the
controller sees only the virtual robot's shape at the present time -- never the operator's
commands, never the future.

* :class:`VirtualRobot` -- the live virtual robot (``apply`` a command, ``advance`` in time);
* :func:`virtual_trajectory` -- timed commands run through it ahead of a simulated trial,
  giving a :class:`VirtualTrajectory`: a tip reference and a time-varying shape reference.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..control import Command
from ..model import backbone as model_backbone
from ..model import tip as model_tip
from ..references import Reference
from ..robot import RobotSpec

__all__ = ["VirtualRobot", "VirtualTrajectory", "virtual_trajectory"]


class VirtualRobot:
    """The operator's virtual robot (the nominal model).

    ``apply(cmd)`` handles ``jog`` (the target entry ``3 segment + axis`` moves by ``steps``
    jog steps, clipped to the limits) and ``home`` (target = straight robot); ``advance(dt)``
    moves the actuation toward the target at ``speed`` m/s per entry.  ``q``, ``target`` (nq,).
    """

    def __init__(
        self,
        spec: RobotSpec,
        speed: float = 0.02,
        jog_c: float = 5e-4,
        jog_dl: float = 1e-3,
        q0: ArrayLike | None = None,
    ) -> None:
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
            self.target[j] = float(
                np.clip(self.target[j] + cmd.steps * self.jog[j], self.spec.q_min[j], self.spec.q_max[j])
            )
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
    interpolated (held after the end).  A tip :class:`~cwbc.references.Reference` and a
    time-varying shape reference (``backbones``) for the simulation runner."""

    spec: RobotSpec = field(repr=False, default=None)  # type: ignore[assignment]
    times: np.ndarray = field(default=None, repr=False)  # type: ignore[arg-type]  # given by virtual_trajectory
    q: np.ndarray = field(default=None, repr=False)  # type: ignore[arg-type]
    name: str = "teleop"
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:  # type: ignore[override]
        return float(self.times[-1])

    def q_at(self, t: ArrayLike) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        out = np.stack([np.interp(flat, self.times, self.q[:, j]) for j in range(self.q.shape[1])], axis=-1)
        return out.reshape(t.shape + (self.q.shape[1],))

    def positions(self, t: ArrayLike) -> np.ndarray:
        return model_tip(self.spec, self.q_at(t))

    def backbones(self, spec: RobotSpec, t: ArrayLike, points_per_segment: int) -> np.ndarray:
        """Virtual backbone at times ``t (n,)`` -> ``(n, m, 3)``."""
        return model_backbone(spec, self.q_at(t), points_per_segment)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "duration": self.duration, **dict(self.params)}


def virtual_trajectory(
    spec: RobotSpec,
    commands: Sequence[tuple[float, Command]],
    duration: float,
    dt: float = 0.01,
    robot: VirtualRobot | None = None,
    params: Mapping[str, Any] | None = None,
) -> VirtualTrajectory:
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
