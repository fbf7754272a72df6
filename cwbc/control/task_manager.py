"""Task manager: operator intents -> controller weights and bounds, changed while it runs.

The paper's task manager (Kasaei et al. 2025, "Task Manager") is a policy layer between the
operator and the whole-body controller: it maps commands and task descriptors to the weights
``{w_tip, w_shape, w_u, w_term, w_obs, clearance}`` and the actuation bounds
``{q_min, q_max}`` without rebuilding the controller.

Modes (they compose; ``balanced`` is the empty set, i.e. the base weights and bounds):

==============  ===============================================================================
clearance       prioritize wall distance: ``clearance += clearance_extra`` (default +0.01 m),
                ``w_obs *= clearance_obs_scale`` (x10), speed cap ``clearance_speed`` (0.4)
advance         prioritize direct tip progress: ``w_tip, w_term *= advance_tip_scale`` (x3),
                ``w_shape *= advance_shape_scale`` (x0.02), ``w_u *= advance_u_scale`` (x0.2),
                speed cap ``advance_speed`` (1.0: the full rate limit)
directional     a preferred direction d (unit, world frame): tip errors along d weigh
                ``directional_along`` (x2), across it ``directional_across`` (x0.2); realized
                with ``CostWeights.tip_metric = a d d^T + b (I - d d^T)``
segment-free    chosen segments: shape term x ``free_shape_scale`` (0: relaxed) and the full
                hardware limits for their actuation (even if the base bounds are narrower)
segment-stiff   chosen segments: shape term x ``stiff_shape_scale`` (x5) and their actuation
                bounds narrowed to ``+- stiff_range_fraction / 2`` of the hardware range around
                the actuation at the moment the mode is switched on
==============  ===============================================================================

Speed cap: besides position bounds the manager bounds the actuation *speed*: every entry moves at
most ``speed * rate_limit * dt`` per step, ``speed`` a fraction of the hardware rate limit --
``balanced_speed`` (0.5) by default, ``advance_speed`` (1.0) with advance, ``clearance_speed``
(0.4) with clearance (the smallest wins when both are on).  With this robot and controller the
time to reach a target is set by how fast the actuation may move (the tip-tracking weights
already dominate the objective), so "direct progress" means: the operator unlocks the full rate.
The controller plans inside the position bounds; the filter clips its command into the rate
window.  (Handing the rate window to MPPI as its bounds was tried: a box that tight distorts the
LQ guide, and the shape stopped converging -- 6.4 mm shape error left on a distal bend.)

Composition: multipliers multiply, the clearance adds, bounds intersect (free widens only its
own segments); a segment cannot be free and stiff at once (rejected).

Transitions: a change never takes effect at once.  Weights move from the values in use to the
new target linearly over ``transition_time`` (convex combinations of valid weights are valid:
non-negative, positive semi-definite tip metric).  Bounds move the same way, but at most
``rate_limit * dt`` per step in every entry, and the command filter (:meth:`TaskManager.filter`)
moves each entry at most ``speed * rate_limit * dt`` from the previous command and clips it into
the bounds in effect.  Because those bounds move no faster than the command may, the previous
command is always within reach of the new box: no step ever exceeds the rate limit, and no
command ever leaves the bounds, which never leave the robot's hardware limits.

Changes arrive as :class:`Command` objects -- parsed from a text line (:func:`parse_command`,
scripts and the keyboard), from a JSON object (:func:`command_from_json`, a stream of JSON
lines on stdin) -- through one entry point, :meth:`TaskManager.submit`.  Every change is
validated (unknown mode, negative weight, bounds outside the hardware limits, a zero direction,
conflicting segments: rejected with a reason, state unchanged) and logged with its time
(:attr:`TaskManager.history`).

Command text (one per line; segments are numbered from 1 at the base; ``#`` starts a comment):

    mode balanced                     # exactly these modes (comma-separated), none = balanced
    mode clearance,advance
    enable clearance | disable advance | toggle clearance
    enable directional 1 0 0          # direction x, y, z (normalized)
    enable segment-free 2             # segments (1-based), comma-separated
    enable segment-stiff 1,2
    set w_tip=200 clearance=0.03      # base weights (CostWeights fields)
    bounds MIN1,..,MINnq MAX1,..,MAXnq   # base bounds (m), inside the hardware limits
    jog 2 c1 +3                       # virtual robot (tele-operation): segment, axis dL|c1|c2, steps
    key w                             # a keyboard key, through the keyboard map
    home | quit

JSON lines: ``{"cmd": "enable", "mode": "directional", "direction": [1, 0, 0]}``,
``{"cmd": "mode", "modes": ["clearance"]}``, ``{"cmd": "set", "weights": {"w_tip": 200}}``,
``{"cmd": "bounds", "q_min": [...], "q_max": [...]}``, ``{"cmd": "jog", "segment": 2,
"axis": "c1", "steps": 3}``, ``{"cmd": "key", "key": "w"}``, or ``{"text": "enable clearance"}``;
an optional ``"t"`` (s) schedules it.

Shapes: nq actuation size.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..robot import RobotSpec
from .costs import CostWeights

__all__ = [
    "MODES",
    "ACTIONS",
    "AXES",
    "ModeSettings",
    "Command",
    "Change",
    "TaskManager",
    "ManagedController",
    "parse_command",
    "command_from_json",
    "KEYMAP",
    "KeyState",
    "key_command",
]

#: The named modes (``balanced`` = none of the others active).
MODES = ("balanced", "clearance", "advance", "directional", "segment-free", "segment-stiff")
_COMPOSABLE = MODES[1:]
#: Command actions.  Task-manager actions change weights and bounds; ``jog``/``home``/``quit``
#: are for the tele-operation loop (the task manager ignores them).
ACTIONS = ("mode", "enable", "disable", "toggle", "set", "bounds", "jog", "home", "quit", "noop")
_MANAGER_ACTIONS = ("mode", "enable", "disable", "toggle", "set", "bounds")
#: Actuation axes of a segment, in the order of q: [dL, c1, c2].
AXES = ("dL", "c1", "c2")


def _num(v: Any, name: str, lo: float | None = None, hi: float | None = None, open_lo: bool = False) -> float:
    if isinstance(v, bool):
        raise ValueError(f"{name} must be a number, got {v!r}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if lo is not None and (f < lo or (open_lo and f == lo)):
        raise ValueError(f"{name} must be {'>' if open_lo else '>='} {lo}, got {f}")
    if hi is not None and f > hi:
        raise ValueError(f"{name} must be <= {hi}, got {f}")
    return f


@dataclass(frozen=True)
class ModeSettings:
    """What each mode does and how fast changes happen (see the module table).  SI units.

    rate_limit : largest change of any actuation entry per second (m/s, default 0.05 = the
        hardware host's default ``--max-rate``); no command ever moves more than
        ``rate_limit * dt`` per step.  balanced_speed / advance_speed / clearance_speed : the
        speed cap of each mode as a fraction of ``rate_limit``.  transition_time : seconds a
        weight change takes (> 0).
    """

    clearance_extra: float = 0.01
    clearance_obs_scale: float = 10.0
    advance_tip_scale: float = 3.0
    advance_shape_scale: float = 0.02
    advance_u_scale: float = 0.2
    directional_along: float = 2.0
    directional_across: float = 0.2
    free_shape_scale: float = 0.0
    stiff_shape_scale: float = 5.0
    stiff_range_fraction: float = 0.2
    transition_time: float = 0.5
    rate_limit: float = 0.05
    balanced_speed: float = 0.5
    advance_speed: float = 1.0
    clearance_speed: float = 0.4

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _num(getattr(self, f.name), f"ModeSettings.{f.name}", 0.0))
        if self.stiff_range_fraction > 1:
            raise ValueError(f"ModeSettings.stiff_range_fraction must be in [0, 1], got {self.stiff_range_fraction}")
        for name in ("balanced_speed", "advance_speed", "clearance_speed"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"ModeSettings.{name} is a fraction of rate_limit in (0, 1], got {v}")
        for name in ("transition_time", "rate_limit", "clearance_obs_scale", "advance_tip_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ModeSettings.{name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Command:
    """One operator or script command (see the module docstring for the text form).

    action : one of :data:`ACTIONS`.  modes : mode names (mode/enable/disable/toggle).
    direction : (3,) for ``directional``.  segments : 0-based segment indices.  weights : base
    weight changes (``set``).  q_min / q_max : base bounds (``bounds``).  segment, axis, steps :
    a jog of the virtual robot (axis 0 dL, 1 c1, 2 c2).  source : who sent it; text : as typed.
    """

    action: str
    modes: tuple[str, ...] = ()
    direction: tuple[float, float, float] | None = None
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
            d = tuple(_num(v, "direction") for v in self.direction)
            if len(d) != 3:
                raise ValueError(f"direction must have 3 entries (x, y, z), got {len(d)}")
            object.__setattr__(self, "direction", d)
        if self.action == "jog":
            if self.axis not in (0, 1, 2):
                raise ValueError(f"jog axis must be one of {AXES}, got index {self.axis}")
            object.__setattr__(self, "steps", _num(self.steps, "jog steps"))
        if not self.text:
            object.__setattr__(self, "text", self.describe())

    @property
    def for_manager(self) -> bool:
        """True when the task manager handles it (weights, modes, bounds)."""
        return self.action in _MANAGER_ACTIONS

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
            return "bounds " + ",".join(f"{v:g}" for v in self.q_min or ()) + " " + ",".join(f"{v:g}" for v in self.q_max or ())
        if a == "jog":
            return f"jog {self.segment + 1} {AXES[self.axis]} {self.steps:+g}"
        return a

    def to_json(self) -> dict[str, Any]:
        """A JSON object that :func:`command_from_json` reads back."""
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
        return {"t": round(self.t, 6), "text": self.text, "source": self.source, "accepted": self.accepted,
                "reason": self.reason, "modes": list(self.modes) or ["balanced"], "kind": self.kind}


# ----------------------------------------------------------------------------- parsing
def _segments(text: str) -> tuple[int, ...]:
    try:
        vals = [int(s) for s in text.replace(" ", ",").split(",") if s]
    except ValueError:
        raise ValueError(f"segments must be integers (1 = base), got {text!r}") from None
    if not vals:
        raise ValueError("give at least one segment (1 = base)")
    if any(v < 1 for v in vals):
        raise ValueError(f"segments are numbered from 1 at the base, got {vals}")
    return tuple(sorted({v - 1 for v in vals}))


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.replace(" ", ",").split(",") if v)
    except ValueError:
        raise ValueError(f"{name} must be comma-separated numbers, got {text!r}") from None


def _axis(v: Any) -> int:
    if isinstance(v, str) and v in AXES:
        return AXES.index(v)
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= int(v) < 3:
        return int(v)
    raise ValueError(f"axis must be one of {', '.join(AXES)}, got {v!r}")


def parse_command(text: str, source: str = "script") -> Command:
    """Parse one command line (module docstring grammar) into a :class:`Command`;
    ``ValueError`` naming what is wrong."""
    raw = text.split("#", 1)[0].strip()
    if not raw:
        return Command("noop", source=source, text="")
    parts = raw.split()
    a = parts[0].lower()
    rest = parts[1:]
    if a == "mode":
        if not rest:
            raise ValueError("mode needs a name, e.g. 'mode balanced' or 'mode clearance,advance'")
        names = tuple(n for n in ",".join(rest).split(",") if n)
        names = tuple(n for n in names if n != "balanced")
        return Command("mode", modes=names, source=source, text=raw)
    if a in ("enable", "disable", "toggle"):
        if not rest:
            raise ValueError(f"{a} needs a mode name ({', '.join(_COMPOSABLE)})")
        mode = rest[0]
        direction = None
        segs: tuple[int, ...] = ()
        args = rest[1:]
        if mode == "directional" and a != "disable":
            vals = _floats(" ".join(args), "direction")
            if len(vals) != 3:
                raise ValueError("directional needs a direction: 'enable directional X Y Z'")
            direction = vals  # type: ignore[assignment]
        elif mode in ("segment-free", "segment-stiff") and a != "disable":
            segs = _segments(" ".join(args))
        elif mode in ("segment-free", "segment-stiff") and args:
            segs = _segments(" ".join(args))
        elif args:
            raise ValueError(f"{a} {mode} takes no arguments, got {' '.join(args)!r}")
        return Command(a, modes=(mode,), direction=direction, segments=segs, source=source, text=raw)
    if a == "set":
        if not rest:
            raise ValueError("set needs NAME=VALUE pairs, e.g. 'set w_tip=200'")
        w: dict[str, float] = {}
        for item in rest:
            k, sep, v = item.partition("=")
            if not sep:
                raise ValueError(f"set expects NAME=VALUE, got {item!r}")
            w[k] = _num(v, k)
        return Command("set", weights=w, source=source, text=raw)
    if a == "bounds":
        if len(rest) != 2:
            raise ValueError("bounds expects two comma-separated vectors: 'bounds MIN1,...,MINn MAX1,...,MAXn'")
        return Command("bounds", q_min=_floats(rest[0], "q_min"), q_max=_floats(rest[1], "q_max"), source=source, text=raw)
    if a == "jog":
        if len(rest) != 3:
            raise ValueError("jog expects SEGMENT AXIS STEPS, e.g. 'jog 2 c1 +3'")
        seg = _segments(rest[0])
        if len(seg) != 1:
            raise ValueError("jog moves one segment")
        return Command("jog", segment=seg[0], axis=_axis(rest[1]), steps=_num(rest[2], "jog steps"), source=source, text=raw)
    if a == "key":
        if len(rest) != 1 or len(rest[0]) != 1:
            raise ValueError("key expects one character, e.g. 'key w'")
        cmd = key_command(rest[0], KeyState(), source=source)
        if cmd is None:
            raise ValueError(f"key {rest[0]!r} is not in the keyboard map")
        return cmd
    if a in ("home", "quit", "noop"):
        if rest:
            raise ValueError(f"{a} takes no arguments")
        return Command(a, source=source, text=raw)
    raise ValueError(f"unknown command {a!r}; accepted: mode, enable, disable, toggle, set, bounds, jog, key, home, quit")


def command_from_json(obj: Any, source: str = "stdin") -> tuple[float | None, Command]:
    """A JSON object (or its text) -> ``(t or None, Command)``; ``ValueError`` when malformed."""
    if isinstance(obj, (str, bytes)):
        try:
            obj = json.loads(obj)
        except json.JSONDecodeError as exc:
            raise ValueError(f"not valid JSON: {exc}") from None
    if not isinstance(obj, Mapping):
        raise ValueError(f"a command must be a JSON object, got {type(obj).__name__}")
    t = obj.get("t")
    if t is not None:
        t = _num(t, "t", 0.0)
    if "text" in obj:
        return t, parse_command(str(obj["text"]), source)
    a = obj.get("cmd")
    if not isinstance(a, str):
        raise ValueError('a command object needs "cmd" (e.g. {"cmd": "enable", "mode": "clearance"}) or "text"')
    known = {"t", "cmd", "mode", "modes", "direction", "segments", "weights", "q_min", "q_max", "segment", "axis", "steps", "key"}
    unknown = set(obj) - known
    if unknown:
        raise ValueError(f"unknown field(s) {sorted(unknown)} in command; accepted: {sorted(known)}")
    try:
        if a == "mode":
            modes = obj.get("modes", obj.get("mode", []))
            if isinstance(modes, str):
                modes = [modes]
            return t, Command("mode", modes=tuple(m for m in modes if m != "balanced"), source=source)
        if a in ("enable", "disable", "toggle"):
            segs = obj.get("segments", ())
            if isinstance(segs, int):
                segs = [segs]
            if any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in segs):
                raise ValueError(f"segments are integers numbered from 1 at the base, got {segs}")
            d = obj.get("direction")
            return t, Command(a, modes=(str(obj.get("mode")),), direction=None if d is None else tuple(d),
                              segments=tuple(sorted({s - 1 for s in segs})), source=source)
        if a == "set":
            w = obj.get("weights")
            if not isinstance(w, Mapping) or not w:
                raise ValueError('set needs "weights": {"name": value, ...}')
            return t, Command("set", weights={str(k): _num(v, str(k)) for k, v in w.items()}, source=source)
        if a == "bounds":
            return t, Command("bounds", q_min=tuple(float(v) for v in obj["q_min"]),
                              q_max=tuple(float(v) for v in obj["q_max"]), source=source)
        if a == "jog":
            seg = obj.get("segment")
            if isinstance(seg, bool) or not isinstance(seg, int) or seg < 1:
                raise ValueError(f"jog segment must be an integer >= 1 (1 = base), got {seg!r}")
            return t, Command("jog", segment=seg - 1, axis=_axis(obj.get("axis")), steps=obj.get("steps", 1), source=source)
        if a == "key":
            k = obj.get("key")
            cmd = key_command(k, KeyState(), source=source) if isinstance(k, str) and len(k) == 1 else None
            if cmd is None:
                raise ValueError(f"key {k!r} is not in the keyboard map")
            return t, cmd
        return t, Command(a, source=source)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"malformed {a} command: {exc}") from None


# ----------------------------------------------------------------------------- keyboard
#: Keyboard map.  Virtual robot: 1-9 select the segment, w/s bend (c1 +/-), a/d bend (c2 +/-),
#: r/f extend/retract (dL), h home.  Modes: c clearance, v advance, X/Y/Z directional along an
#: axis, F / S segment-free / -stiff for the selected segment (all toggles), b balanced.  q quits.
KEYMAP: Mapping[str, str] = {
    "w": "jog c1 +1", "s": "jog c1 -1", "a": "jog c2 -1", "d": "jog c2 +1", "r": "jog dL +1", "f": "jog dL -1",
    "h": "home", "c": "toggle clearance", "v": "toggle advance", "b": "mode balanced",
    "X": "toggle directional 1 0 0", "Y": "toggle directional 0 1 0", "Z": "toggle directional 0 0 1",
    "F": "toggle segment-free", "S": "toggle segment-stiff", "q": "quit",
}


@dataclass
class KeyState:
    """Keyboard-side state: the selected segment (0-based)."""

    segment: int = 0


def key_command(key: str, state: KeyState, source: str = "keyboard", n_segments: int = 9) -> Command | None:
    """One key press -> a Command (or None: a segment selection, or an unmapped key)."""
    if key.isdigit() and key != "0":
        if int(key) <= n_segments:
            state.segment = int(key) - 1
        return None
    spec = KEYMAP.get(key)
    if spec is None:
        return None
    parts = spec.split()
    if parts[0] == "jog":
        return Command("jog", segment=state.segment, axis=AXES.index(parts[1]), steps=float(parts[2]), source=source,
                       text=f"key {key}: jog {state.segment + 1} {parts[1]} {parts[2]}")
    if parts[-1] in ("segment-free", "segment-stiff"):
        return Command(parts[0], modes=(parts[1],), segments=(state.segment,), source=source,
                       text=f"key {key}: {spec} {state.segment + 1}")
    cmd = parse_command(spec, source)
    return dataclasses.replace(cmd, text=f"key {key}: {spec}")


# ----------------------------------------------------------------------------- manager
def _blend_weights(a: CostWeights, b: CostWeights, alpha: float, n_segments: int) -> CostWeights:
    """Convex combination ``(1 - alpha) a + alpha b`` of two weight sets (valid by convexity)."""
    if alpha >= 1.0:
        return b
    if alpha <= 0.0:
        return a
    d: dict[str, Any] = {}
    for name in ("w_tip", "w_shape", "w_u", "w_term", "w_obs", "clearance", "clearance_margin", "obstacle_ramp", "w_posture"):
        d[name] = (1 - alpha) * getattr(a, name) + alpha * getattr(b, name)
    if a.tip_metric is not None or b.tip_metric is not None:
        Ma = np.eye(3) if a.tip_metric is None else np.array(a.tip_metric)
        Mb = np.eye(3) if b.tip_metric is None else np.array(b.tip_metric)
        M = (1 - alpha) * Ma + alpha * Mb
        d["tip_metric"] = 0.5 * (M + M.T)
    if a.segment_shape_scale is not None or b.segment_shape_scale is not None:
        sa = np.ones(n_segments) if a.segment_shape_scale is None else np.array(a.segment_shape_scale)
        sb = np.ones(n_segments) if b.segment_shape_scale is None else np.array(b.segment_shape_scale)
        d["segment_shape_scale"] = tuple((1 - alpha) * sa + alpha * sb)
    return CostWeights(**d)


class TaskManager:
    """Online re-weighting of a whole-body controller (see the module docstring).

    Parameters
    ----------
    spec : RobotSpec
        The robot; its limits are the hardware limits no bound may leave.
    weights : CostWeights
        Base ("balanced") weights.
    settings : ModeSettings
        What the modes do, the transition time and the rate limit.
    dt : float
        Control period (s): the rate limit per step is ``settings.rate_limit * dt``.
    base_bounds : None or (q_min (nq,), q_max (nq,))
        Balanced actuation bounds (default: the hardware limits); validated.
    modes : iterable of mode names active from the start (default none = balanced).
    on_change : callable(Change) or None, called for every submitted change (live logs).
    """

    def __init__(
        self,
        spec: RobotSpec,
        weights: CostWeights | None = None,
        settings: ModeSettings | None = None,
        dt: float = 0.05,
        base_bounds: tuple[Any, Any] | None = None,
        modes: Iterable[str] = (),
        on_change: Callable[[Change], None] | None = None,
    ) -> None:
        if not isinstance(spec, RobotSpec):
            raise ValueError(f"spec must be a RobotSpec, got {type(spec).__name__}")
        self.spec = spec
        self.base_weights = CostWeights() if weights is None else weights
        if not isinstance(self.base_weights, CostWeights):
            raise ValueError(f"weights must be a CostWeights, got {type(weights).__name__}")
        self.base_weights.point_scale(spec.n_segments, 1)
        self.settings = ModeSettings() if settings is None else settings
        if not isinstance(self.settings, ModeSettings):
            raise ValueError(f"settings must be a ModeSettings, got {type(settings).__name__}")
        self.dt = _num(dt, "dt", 0.0, open_lo=True)
        self.max_step = self.settings.rate_limit * self.dt
        self.on_change = on_change
        self.history: list[Change] = []
        if base_bounds is None:
            self.base_lo, self.base_hi = spec.q_min.copy(), spec.q_max.copy()
        else:
            self.base_lo, self.base_hi = self._check_bounds(base_bounds[0], base_bounds[1])
        self._active: dict[str, dict[str, Any]] = {}
        for m in modes:
            if m == "balanced":
                continue
            if m in ("directional", "segment-free", "segment-stiff"):
                raise ValueError(f"mode {m!r} needs arguments; submit it as a command (e.g. 'enable {m} ...')")
            if m not in _COMPOSABLE:
                raise ValueError(f"unknown mode {m!r}; accepted: {', '.join(MODES)}")
            self._active[m] = {}
        self.t = 0.0
        tw, tlo, thi = self._compose(self._active)
        self._w_from = self._w_to = self._w_now = tw
        self._v_from = self._v_to = self._v_now = self._speed(self._active)
        self._alpha_w = 1.0
        self._b_from = (tlo, thi)
        self._b_to = (tlo, thi)
        self._alpha_b = 1.0
        self.lo, self.hi = tlo.copy(), thi.copy()
        self._prev_cmd: np.ndarray | None = None

    # ------------------------------------------------------------------ state
    @property
    def modes(self) -> tuple[str, ...]:
        """Active modes (empty = balanced), in the canonical order of :data:`MODES`."""
        return tuple(m for m in _COMPOSABLE if m in self._active)

    @property
    def mode_label(self) -> str:
        parts = []
        for m in self.modes:
            p = self._active[m]
            if m == "directional":
                parts.append("directional(" + ",".join(f"{v:.2g}" for v in p["direction"]) + ")")
            elif m.startswith("segment"):
                parts.append(f"{m}(" + ",".join(str(s + 1) for s in sorted(p["segments"])) + ")")
            else:
                parts.append(m)
        return "+".join(parts) or "balanced"

    @property
    def weights(self) -> CostWeights:
        """The weights in effect now (mid-transition: a blend)."""
        return self._w_now

    @property
    def target_weights(self) -> CostWeights:
        return self._w_to

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds in effect now ``(q_min, q_max)`` (copies)."""
        return self.lo.copy(), self.hi.copy()

    @property
    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._b_to[0].copy(), self._b_to[1].copy()

    @property
    def in_transition(self) -> bool:
        return self._alpha_w < 1.0 or self._alpha_b < 1.0

    def reset(self, q0: Any, t: float = 0.0) -> None:
        """Start (or restart) at actuation ``q0 (nq,)``: the previous command is ``q0``.  If ``q0``
        lies outside the bounds in effect, they are widened to include it (never beyond the
        hardware limits) and then move toward the target at the rate limit, so the first
        commands need not jump."""
        q0 = self.spec.check(q0, "q0").astype(float)
        self.t = float(t)
        self._prev_cmd = q0.copy()
        if np.any(q0 < self.lo) or np.any(q0 > self.hi):
            self.lo = np.minimum(self.lo, q0)
            self.hi = np.maximum(self.hi, q0)
            self._start_bounds_transition(self._b_to)

    # ------------------------------------------------------------------ composition
    def _check_bounds(self, q_min: Any, q_max: Any) -> tuple[np.ndarray, np.ndarray]:
        spec = self.spec
        lo = spec.validate_q(q_min, "q_min").astype(float).copy()
        hi = spec.validate_q(q_max, "q_max").astype(float).copy()
        if lo.shape != (spec.nq,) or hi.shape != (spec.nq,):
            raise ValueError(f"q_min and q_max must have {spec.nq} entries each, got {lo.size} and {hi.size}")
        spec.check(lo, "q_min")
        spec.check(hi, "q_max")
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"q_min[{j}] ({spec.q_labels()[j]}) = {lo[j]:.6g} m is above q_max[{j}] = {hi[j]:.6g} m")
        return lo, hi

    def _compose(self, active: Mapping[str, Mapping[str, Any]]) -> tuple[CostWeights, np.ndarray, np.ndarray]:
        """Target weights and bounds of a set of active modes."""
        s, w, spec = self.settings, self.base_weights, self.spec
        ns = spec.n_segments
        ch: dict[str, Any] = {}
        if "clearance" in active:
            ch["clearance"] = w.clearance + s.clearance_extra
            ch["w_obs"] = w.w_obs * s.clearance_obs_scale
        if "advance" in active:
            ch["w_tip"] = w.w_tip * s.advance_tip_scale
            ch["w_term"] = w.w_term * s.advance_tip_scale
            ch["w_shape"] = w.w_shape * s.advance_shape_scale
            ch["w_u"] = w.w_u * s.advance_u_scale
        if "directional" in active:
            d = np.asarray(active["directional"]["direction"], dtype=float)
            P = np.outer(d, d)
            ch["tip_metric"] = s.directional_along * P + s.directional_across * (np.eye(3) - P)
        lo, hi = self.base_lo.copy(), self.base_hi.copy()
        free = set(active.get("segment-free", {}).get("segments", ()))
        stiff = set(active.get("segment-stiff", {}).get("segments", ()))
        if free or stiff:
            scale = np.ones(ns) if w.segment_shape_scale is None else np.array(w.segment_shape_scale, dtype=float)
            for i in free:
                scale[i] *= s.free_shape_scale
                lo[3 * i : 3 * i + 3] = spec.q_min[3 * i : 3 * i + 3]
                hi[3 * i : 3 * i + 3] = spec.q_max[3 * i : 3 * i + 3]
            centers = active.get("segment-stiff", {}).get("centers", {})
            for i in stiff:
                scale[i] *= s.stiff_shape_scale
                sl = slice(3 * i, 3 * i + 3)
                half = 0.5 * s.stiff_range_fraction * (spec.q_max[sl] - spec.q_min[sl])
                c = np.clip(np.asarray(centers[i], dtype=float), lo[sl], hi[sl])
                lo[sl] = np.maximum(lo[sl], c - half)
                hi[sl] = np.minimum(hi[sl], c + half)
            ch["segment_shape_scale"] = tuple(scale)
        return (w.replace(**ch) if ch else w), lo, hi

    def _speed(self, active: Mapping[str, Any]) -> float:
        """Speed cap (fraction of the rate limit) of a set of active modes."""
        s = self.settings
        v = s.balanced_speed
        if "advance" in active:
            v = s.advance_speed
        if "clearance" in active:
            v = min(v, s.clearance_speed) if "advance" in active else s.clearance_speed
        return v

    @property
    def step_cap(self) -> float:
        """Largest change of any entry this step (m): ``speed * rate_limit * dt`` <= ``max_step``."""
        return min(self._v_now * self.max_step, self.max_step)

    def _start_bounds_transition(self, target: tuple[np.ndarray, np.ndarray]) -> None:
        self._b_from = (self.lo.copy(), self.hi.copy())
        self._b_to = (target[0].copy(), target[1].copy())
        self._alpha_b = 0.0 if (np.any(self._b_from[0] != target[0]) or np.any(self._b_from[1] != target[1])) else 1.0

    def _retarget(self) -> None:
        w, lo, hi = self._compose(self._active)
        self._w_from = self._w_now
        self._w_to = w
        self._v_from = self._v_now
        self._v_to = self._speed(self._active)
        self._alpha_w = 0.0
        self._start_bounds_transition((lo, hi))

    # ------------------------------------------------------------------ commands
    def submit(self, cmd: Command, t: float | None = None, q: Any = None) -> Change:
        """Validate and apply one command at time ``t`` (s; default the manager's clock) with the
        current actuation ``q (nq,)`` (used by ``segment-stiff``; default the last command).
        Never raises for a bad command: it is rejected, logged with the reason and the state
        is left unchanged.  Commands that are not for the manager (jog, home, quit) are logged
        and ignored.  Returns the :class:`Change`."""
        t = self.t if t is None else float(t)
        try:
            if not isinstance(cmd, Command):
                raise ValueError(f"expected a Command, got {type(cmd).__name__}")
            kind = "manager" if cmd.for_manager else "session"
            if cmd.for_manager:
                self._apply(cmd, q)
            change = Change(t, cmd.text, cmd.source, True, "", self.modes, kind)
        except ValueError as exc:
            change = Change(t, getattr(cmd, "text", repr(cmd)), getattr(cmd, "source", "?"), False, str(exc), self.modes)
        self.history.append(change)
        if self.on_change is not None:
            self.on_change(change)
        return change

    def submit_text(self, text: str, t: float | None = None, q: Any = None, source: str = "api") -> Change:
        """Parse and submit one command line; a parse error is a rejected change."""
        try:
            cmd = parse_command(text, source)
        except ValueError as exc:
            change = Change(self.t if t is None else float(t), text.strip(), source, False, str(exc), self.modes)
            self.history.append(change)
            if self.on_change is not None:
                self.on_change(change)
            return change
        return self.submit(cmd, t, q)

    def set_modes(self, *modes: str, t: float | None = None) -> None:
        """Convenience: ``mode`` command; ``ValueError`` if rejected."""
        ch = self.submit(Command("mode", modes=tuple(m for m in modes if m != "balanced")), t)
        if not ch.accepted:
            raise ValueError(ch.reason)

    def enable(self, mode: str, t: float | None = None, q: Any = None, direction: Any = None, segments: Sequence[int] = ()) -> None:
        """Convenience: ``enable`` (segments 0-based here); ``ValueError`` if rejected."""
        ch = self.submit(Command("enable", modes=(mode,), direction=None if direction is None else tuple(direction),
                                 segments=tuple(segments)), t, q)
        if not ch.accepted:
            raise ValueError(ch.reason)

    def disable(self, mode: str, t: float | None = None) -> None:
        ch = self.submit(Command("disable", modes=(mode,)), t)
        if not ch.accepted:
            raise ValueError(ch.reason)

    def _mode_params(self, cmd: Command, q: np.ndarray) -> dict[str, Any]:
        m = cmd.modes[0]
        ns = self.spec.n_segments
        if m == "directional":
            if cmd.direction is None:
                raise ValueError("directional needs a direction (x, y, z)")
            d = np.asarray(cmd.direction, dtype=float)
            n = float(np.linalg.norm(d))
            if n < 1e-9:
                raise ValueError("the direction of directional mode must not be zero")
            return {"direction": tuple(d / n)}
        if m in ("segment-free", "segment-stiff"):
            if not cmd.segments:
                raise ValueError(f"{m} needs segments (1 = base)")
            bad = [s + 1 for s in cmd.segments if not 0 <= s < ns]
            if bad:
                raise ValueError(f"segment(s) {bad} do not exist; the robot has segments 1..{ns}")
            p: dict[str, Any] = {"segments": frozenset(cmd.segments)}
            if m == "segment-stiff":
                p["centers"] = {s: tuple(q[3 * s : 3 * s + 3]) for s in cmd.segments}
            return p
        return {}

    def _apply(self, cmd: Command, q: Any) -> None:
        if q is None:
            q_arr = self._prev_cmd if self._prev_cmd is not None else 0.5 * (self.lo + self.hi)
        else:
            q_arr = np.clip(self.spec.check(q, "q", tol=1e-9), self.spec.q_min, self.spec.q_max)
        a = cmd.action
        new = {k: dict(v) for k, v in self._active.items()}
        if a == "mode":
            for m in cmd.modes:
                if m in ("directional", "segment-free", "segment-stiff"):
                    raise ValueError(f"'mode' cannot set {m} (it needs arguments); use 'enable {m} ...'")
            new = {m: {} for m in cmd.modes}  # 'mode' replaces the whole set
        elif a in ("enable", "disable", "toggle"):
            m = cmd.modes[0]
            if m == "balanced":
                new = {}
            else:
                on = a == "enable" or (a == "toggle" and not self._has(m, cmd))
                if on:
                    params = self._mode_params(cmd, q_arr)
                    if m in ("segment-free", "segment-stiff") and m in new:
                        old = new[m]
                        segs = set(old["segments"]) | set(params["segments"])
                        params["segments"] = frozenset(segs)
                        if m == "segment-stiff":
                            params["centers"] = {**old["centers"], **params["centers"]}
                    new[m] = params
                elif m in new:
                    if m in ("segment-free", "segment-stiff") and cmd.segments:
                        segs = set(new[m]["segments"]) - set(cmd.segments)
                        if segs:
                            new[m]["segments"] = frozenset(segs)
                        else:
                            del new[m]
                    else:
                        del new[m]
        elif a == "set":
            self.base_weights = self.base_weights.replace(**dict(cmd.weights))  # validates (>= 0, known)
            self.base_weights.point_scale(self.spec.n_segments, 1)
        elif a == "bounds":
            self.base_lo, self.base_hi = self._check_bounds(cmd.q_min, cmd.q_max)
        free = set(new.get("segment-free", {}).get("segments", ()))
        stiff = set(new.get("segment-stiff", {}).get("segments", ()))
        both = free & stiff
        if both:
            raise ValueError(f"segment(s) {sorted(s + 1 for s in both)} cannot be free and stiff at once; disable one first")
        self._active = new
        self._retarget()

    def _has(self, m: str, cmd: Command) -> bool:
        if m not in self._active:
            return False
        if m in ("segment-free", "segment-stiff") and cmd.segments:
            return set(cmd.segments) <= set(self._active[m]["segments"])
        return True

    # ------------------------------------------------------------------ time
    def update(self, t: float | None = None) -> tuple[CostWeights, np.ndarray, np.ndarray]:
        """Advance the transitions by one control period (``t``, when given, is recorded as the
        manager's clock) and return ``(weights, q_min, q_max)`` in effect for this step."""
        self.t = self.t + self.dt if t is None else float(t)
        s = self.settings
        if self._alpha_w < 1.0:
            self._alpha_w = min(1.0, self._alpha_w + self.dt / s.transition_time)
            self._w_now = _blend_weights(self._w_from, self._w_to, self._alpha_w, self.spec.n_segments)
            a = self._alpha_w
            self._v_now = self._v_to if a >= 1.0 else (1 - a) * self._v_from + a * self._v_to
        if self._alpha_b < 1.0:
            lo0, hi0 = self._b_from
            lo1, hi1 = self._b_to
            span = float(max(np.abs(lo1 - lo0).max(), np.abs(hi1 - hi0).max()))
            inc = self.dt / s.transition_time
            if span > 0:  # the bounds move no faster than a command may (the speed cap of this step)
                inc = min(inc, self.step_cap / span)
            self._alpha_b = min(1.0, self._alpha_b + inc)
            if self._alpha_b >= 1.0:
                self.lo, self.hi = lo1.copy(), hi1.copy()
            else:
                a = self._alpha_b
                self.lo = (1 - a) * lo0 + a * lo1
                self.hi = (1 - a) * hi0 + a * hi1
                # float round-off must never leave the hardware limits or invert the box
                np.clip(self.lo, self.spec.q_min, self.spec.q_max, out=self.lo)
                np.clip(self.hi, self.lo, self.spec.q_max, out=self.hi)
        return self._w_now, self.lo.copy(), self.hi.copy()

    def filter(self, q_cmd: Any, q_prev: Any = None) -> np.ndarray:
        """The command actually sent: the step from the previous command to ``q_cmd (nq,)``
        scaled down (as a whole) so no entry moves more than :attr:`step_cap` (<=
        ``rate_limit * dt``) from the previous command (``q_prev``, default the last
        output) and clipped into the bounds in effect.  ``ValueError`` for a non-finite or
        wrongly shaped command."""
        u = np.asarray(q_cmd, dtype=float)
        if u.shape != (self.spec.nq,) or not np.all(np.isfinite(u)):
            raise ValueError(f"controller command must be {self.spec.nq} finite numbers, got {q_cmd!r}")
        prev = self._prev_cmd if q_prev is None else np.asarray(q_prev, dtype=float)
        if prev is None:
            prev = np.clip(u, self.lo, self.hi)
        cap = self.step_cap
        d = u - prev
        big = float(np.abs(d).max())
        # scale the whole step (not entry by entry): the command moves along the controller's
        # direction, only slower -- clipping entries separately bends the path it checked for
        # obstacles (measured: 13.7 mm clearance left of 20 mm when it did)
        out = prev + d * (cap / big) if big > cap else u.copy()
        np.clip(out, prev - cap, prev + cap, out=out)  # round-off
        np.clip(out, self.lo, self.hi, out=out)
        self._prev_cmd = out.copy()
        return out

    def attach(self, controller: Any) -> None:
        """Push the weights and bounds in effect into ``controller`` (``set_weights``,
        ``set_bounds`` when it has them)."""
        if hasattr(controller, "set_weights"):
            controller.set_weights(self._w_now)
        if hasattr(controller, "set_bounds"):
            controller.set_bounds(self.lo, self.hi)

    def describe(self) -> dict[str, Any]:
        return {
            "modes": list(self.modes) or ["balanced"],
            "settings": self.settings.to_dict(),
            "base_weights": self.base_weights.to_dict(),
            "base_bounds": {"q_min": self.base_lo.tolist(), "q_max": self.base_hi.tolist()},
            "rate_limit_per_step_m": self.max_step,
            "speed_cap": self._v_now,
        }


class ManagedController:
    """A controller with a task manager attached: every :meth:`step` advances the manager by one
    period, pushes its weights and bounds into the controller, runs it, and filters the command.

    It has the controller protocol (``step``, ``reset``, ``config``), so the simulation runner and
    the live loop use it like any controller.  ``manager.dt`` must equal the controller's
    ``config.dt`` when it has one.
    """

    def __init__(self, controller: Any, manager: TaskManager) -> None:
        if not hasattr(controller, "step"):
            raise ValueError("controller must have a step(q, tip_ref, shape_ref=None, obstacles=None) method")
        dt = getattr(getattr(controller, "config", None), "dt", None)
        if dt is not None and abs(float(dt) - manager.dt) > 1e-12:
            raise ValueError(f"the task manager runs at dt = {manager.dt} s but the controller at {dt} s; make them equal")
        self.controller = controller
        self.manager = manager
        self.config = getattr(controller, "config", None)
        self._started = False
        self.last_raw: np.ndarray | None = None

    def reset(self) -> None:
        if hasattr(self.controller, "reset"):
            self.controller.reset()
        self._started = False

    def _trust_region(self, cap: float) -> None:
        """Plan at the speed the filter lets through.  MPPI's trust region (``config.max_step``
        per horizon step) is lowered to the speed cap: a plan checked for obstacles at 2 mm per
        step but executed at 1.25 mm leaves the path that was checked (measured: 14 mm clearance
        left of 20 mm on a return past a sphere).  Controllers without ``set_max_step`` are
        left alone."""
        c = self.controller
        ms = getattr(self.config, "max_step", None)
        if ms is None or not hasattr(c, "set_max_step"):
            return
        step = min(float(ms), cap)
        if getattr(self, "_reach_step", None) != step:
            c.set_max_step(step)
            self._reach_step = step

    def step(self, q: Any, tip_ref: Any, shape_ref: Any = None, obstacles: Any = None) -> np.ndarray:
        m = self.manager
        if not self._started:
            m.reset(q, m.t)
            self._started = True
        m.update()
        m.attach(self.controller)
        self._trust_region(m.step_cap)
        u = self.controller.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.last_raw = np.asarray(u, dtype=float)
        return m.filter(u)
