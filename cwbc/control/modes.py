"""The data the task manager consumes and logs: the mode names, their settings
(:class:`ModeSettings`), commands (:class:`Command`) and logged changes (:class:`Change`).

The modes are described in :mod:`cwbc.control.task_manager`; commands are written as text or
JSON in the command language of :mod:`cwbc.teleop.commands`.  Shapes: nq actuation size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .._checks import bounded, validate_fields
from .validation import validate_number

__all__ = [
    "MODES",
    "COMPOSABLE_MODES",
    "ACTIONS",
    "MANAGER_ACTIONS",
    "AXES",
    "ModeSettings",
    "Command",
    "Change",
]

#: The named modes (``balanced`` = none of the others active).
MODES = ("balanced", "clearance", "advance", "directional", "segment-free", "segment-stiff")
#: The modes that can be switched on together (all but ``balanced``).
COMPOSABLE_MODES = MODES[1:]
#: Command actions.  Task-manager actions change weights and bounds; ``jog``/``home``/``quit``
#: are for the tele-operation loop (the task manager ignores them).
ACTIONS = ("mode", "enable", "disable", "toggle", "set", "bounds", "jog", "home", "quit", "noop")
#: The actions the task manager applies.
MANAGER_ACTIONS = ("mode", "enable", "disable", "toggle", "set", "bounds")
#: Actuation axes of a segment, in the order of q: [dL, c1, c2].
AXES = ("dL", "c1", "c2")


@dataclass(frozen=True)
class ModeSettings:
    """What each mode does and how fast changes happen (see the table in
    :mod:`cwbc.control.task_manager`).  SI units.

    rate_limit : largest change of any actuation entry per second (m/s, default 0.05 = the
        hardware host's default ``--max-rate``); no command ever moves more than
        ``rate_limit * dt`` per step.  balanced_speed / advance_speed / clearance_speed : the
        speed cap of each mode as a fraction of ``rate_limit``.  transition_time : seconds a
        weight change takes (> 0).
    """

    clearance_extra: float = bounded(0.01, ge=0, unit="m")
    clearance_obs_scale: float = bounded(10.0, gt=0)
    advance_tip_scale: float = bounded(3.0, gt=0)
    advance_shape_scale: float = bounded(0.02, ge=0)
    advance_u_scale: float = bounded(0.2, ge=0)
    directional_along: float = bounded(2.0, ge=0)
    directional_across: float = bounded(0.2, ge=0)
    free_shape_scale: float = bounded(0.0, ge=0)
    stiff_shape_scale: float = bounded(5.0, ge=0)
    stiff_range_fraction: float = bounded(0.2, ge=0, le=1)
    transition_time: float = bounded(0.5, gt=0, unit="s")
    rate_limit: float = bounded(0.05, gt=0, unit="m/s")
    balanced_speed: float = bounded(0.5, gt=0, le=1, unit="(fraction of rate_limit)")
    advance_speed: float = bounded(1.0, gt=0, le=1, unit="(fraction of rate_limit)")
    clearance_speed: float = bounded(0.4, gt=0, le=1, unit="(fraction of rate_limit)")

    def __post_init__(self) -> None:
        validate_fields(self, "ModeSettings.")

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Command:
    """One operator or script command, what :meth:`TaskManager.submit
    <cwbc.control.task_manager.TaskManager.submit>` takes (its text form is the command language
    of :mod:`cwbc.teleop.commands`).

    action : one of :data:`ACTIONS`.  modes : mode names (mode/enable/disable/toggle).
    direction : (3,) for ``directional``.  segments : 0-based segment indices.  weights : base
    weight changes (``set``).  q_min / q_max : base bounds (``bounds``).  segment, axis, steps :
    a jog of the virtual robot (axis 0 dL, 1 c1, 2 c2).  source : who sent it; text : as typed.
    """

    action: str
    modes: tuple[str, ...] = ()
    direction: Sequence[float] | None = None  # 3 numbers; stored as a tuple of 3 floats
    segments: tuple[int, ...] = ()
    weights: Mapping[str, Any] = field(default_factory=dict)
    q_min: tuple[float, ...] | None = None
    q_max: tuple[float, ...] | None = None
    segment: int = 0
    axis: int = 0
    steps: float = 0.0
    source: str = "api"
    text: str = ""

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"unknown command {self.action!r}; accepted: {', '.join(ACTIONS)}")
        for m in self.modes:
            if m not in MODES:
                raise ValueError(f"unknown mode {m!r}; accepted: {', '.join(MODES)}")
        if self.action in ("enable", "disable", "toggle") and len(self.modes) != 1:
            raise ValueError(f"{self.action} takes exactly one mode, got {list(self.modes)}")
        if self.action in ("enable", "toggle") and self.modes == ("balanced",):
            raise ValueError("balanced is the absence of other modes: use 'mode balanced'")
        if self.direction is not None:
            d = tuple(validate_number(v, "direction") for v in self.direction)
            if len(d) != 3:
                raise ValueError(f"direction must have 3 entries (x, y, z), got {len(d)}")
            object.__setattr__(self, "direction", d)
        if self.action == "jog":
            if self.axis not in (0, 1, 2):
                raise ValueError(f"jog axis must be one of {AXES}, got index {self.axis}")
            object.__setattr__(self, "steps", validate_number(self.steps, "jog steps"))
        if not self.text:
            object.__setattr__(self, "text", self.describe())

    @property
    def for_manager(self) -> bool:
        """True when the task manager handles it (weights, modes, bounds)."""
        return self.action in MANAGER_ACTIONS

    def describe(self) -> str:
        a = self.action
        if a == "mode":
            return "mode " + (",".join(self.modes) or "balanced")
        if a in ("enable", "disable", "toggle"):
            extra = ""
            if self.direction is not None:
                extra = " " + " ".join(f"{v:g}" for v in self.direction)
            if self.segments:
                extra += " " + ",".join(str(s + 1) for s in self.segments)
            return f"{a} {self.modes[0]}{extra}"
        if a == "set":
            return "set " + " ".join(f"{k}={v}" for k, v in self.weights.items())
        if a == "bounds":
            return (
                "bounds "
                + ",".join(f"{v:g}" for v in self.q_min or ())
                + " "
                + ",".join(f"{v:g}" for v in self.q_max or ())
            )
        if a == "jog":
            return f"jog {self.segment + 1} {AXES[self.axis]} {self.steps:+g}"
        return a

    def to_json(self) -> dict[str, Any]:
        """A JSON object that :func:`cwbc.teleop.commands.command_from_json` reads back."""
        d: dict[str, Any] = {"cmd": self.action}
        if self.action == "mode":
            d["modes"] = list(self.modes)
        elif self.modes:
            d["mode"] = self.modes[0]
        if self.direction is not None:
            d["direction"] = list(self.direction)
        if self.segments:
            d["segments"] = [s + 1 for s in self.segments]
        if self.weights:
            d["weights"] = dict(self.weights)
        if self.q_min is not None:
            d["q_min"] = list(self.q_min)
            d["q_max"] = list(self.q_max or ())
        if self.action == "jog":
            d.update(segment=self.segment + 1, axis=AXES[self.axis], steps=self.steps)
        return d


@dataclass(frozen=True)
class Change:
    """A logged change: time (s), the command text, its source, whether it was accepted (else
    the reason), and the active modes afterwards."""

    t: float
    text: str
    source: str
    accepted: bool
    reason: str = ""
    modes: tuple[str, ...] = ()
    kind: str = "manager"  # manager (weights, modes, bounds), virtual (jog/home), session (quit)

    def to_dict(self) -> dict[str, Any]:
        return {
            "t": round(self.t, 6),
            "text": self.text,
            "source": self.source,
            "accepted": self.accepted,
            "reason": self.reason,
            "modes": list(self.modes) or ["balanced"],
            "kind": self.kind,
        }
