"""The operator's command language: text lines, JSON objects and key presses ->
:class:`~cwbc.control.modes.Command` objects for the task manager and the tele-operation loop.

Every change reaches the task manager through one entry point,
:meth:`TaskManager.submit <cwbc.control.task_manager.TaskManager.submit>`: a text line with
:func:`submit_text` (scripts and the keyboard, through :func:`parse_command`), a JSON object with
:func:`command_from_json` (a stream of JSON lines on stdin), a key with :func:`key_command`.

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
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..control.modes import AXES, COMPOSABLE_MODES, Change, Command
from ..control.task_manager import TaskManager
from ..control.validation import validate_number

__all__ = [
    "parse_command",
    "command_from_json",
    "KEYMAP",
    "KeyState",
    "key_command",
    "submit_text",
]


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


def _axis(v: object) -> int:
    if isinstance(v, str) and v in AXES:
        return AXES.index(v)
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= int(v) < 3:
        return int(v)
    raise ValueError(f"axis must be one of {', '.join(AXES)}, got {v!r}")


def parse_command(text: str, source: str = "script") -> Command:
    """Parse one command line (the grammar of the module docstring) into a :class:`Command`;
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
            raise ValueError(f"{a} needs a mode name ({', '.join(COMPOSABLE_MODES)})")
        mode = rest[0]
        direction = None
        segs: tuple[int, ...] = ()
        args = rest[1:]
        if mode == "directional" and a != "disable":
            vals = _floats(" ".join(args), "direction")
            if len(vals) != 3:
                raise ValueError("directional needs a direction: 'enable directional X Y Z'")
            direction = vals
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
            w[k] = validate_number(v, k)
        return Command("set", weights=w, source=source, text=raw)
    if a == "bounds":
        if len(rest) != 2:
            raise ValueError("bounds expects two comma-separated vectors: 'bounds MIN1,...,MINn MAX1,...,MAXn'")
        return Command(
            "bounds", q_min=_floats(rest[0], "q_min"), q_max=_floats(rest[1], "q_max"), source=source, text=raw
        )
    if a == "jog":
        if len(rest) != 3:
            raise ValueError("jog expects SEGMENT AXIS STEPS, e.g. 'jog 2 c1 +3'")
        seg = _segments(rest[0])
        if len(seg) != 1:
            raise ValueError("jog moves one segment")
        return Command(
            "jog",
            segment=seg[0],
            axis=_axis(rest[1]),
            steps=validate_number(rest[2], "jog steps"),
            source=source,
            text=raw,
        )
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
    raise ValueError(
        f"unknown command {a!r}; accepted: mode, enable, disable, toggle, set, bounds, jog, key, home, quit"
    )


def command_from_json(obj: object, source: str = "stdin") -> tuple[float | None, Command]:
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
        t = validate_number(t, "t", 0.0)
    if "text" in obj:
        return t, parse_command(str(obj["text"]), source)
    a = obj.get("cmd")
    if not isinstance(a, str):
        raise ValueError('a command object needs "cmd" (e.g. {"cmd": "enable", "mode": "clearance"}) or "text"')
    known = {
        "t",
        "cmd",
        "mode",
        "modes",
        "direction",
        "segments",
        "weights",
        "q_min",
        "q_max",
        "segment",
        "axis",
        "steps",
        "key",
    }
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
            return t, Command(
                a,
                modes=(str(obj.get("mode")),),
                direction=None if d is None else tuple(d),
                segments=tuple(sorted({s - 1 for s in segs})),
                source=source,
            )
        if a == "set":
            w = obj.get("weights")
            if not isinstance(w, Mapping) or not w:
                raise ValueError('set needs "weights": {"name": value, ...}')
            return t, Command("set", weights={str(k): validate_number(v, str(k)) for k, v in w.items()}, source=source)
        if a == "bounds":
            return t, Command(
                "bounds",
                q_min=tuple(float(v) for v in obj["q_min"]),
                q_max=tuple(float(v) for v in obj["q_max"]),
                source=source,
            )
        if a == "jog":
            seg = obj.get("segment")
            if isinstance(seg, bool) or not isinstance(seg, int) or seg < 1:
                raise ValueError(f"jog segment must be an integer >= 1 (1 = base), got {seg!r}")
            return t, Command(
                "jog", segment=seg - 1, axis=_axis(obj.get("axis")), steps=obj.get("steps", 1), source=source
            )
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
    "w": "jog c1 +1",
    "s": "jog c1 -1",
    "a": "jog c2 -1",
    "d": "jog c2 +1",
    "r": "jog dL +1",
    "f": "jog dL -1",
    "h": "home",
    "c": "toggle clearance",
    "v": "toggle advance",
    "b": "mode balanced",
    "X": "toggle directional 1 0 0",
    "Y": "toggle directional 0 1 0",
    "Z": "toggle directional 0 0 1",
    "F": "toggle segment-free",
    "S": "toggle segment-stiff",
    "q": "quit",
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
        return Command(
            "jog",
            segment=state.segment,
            axis=AXES.index(parts[1]),
            steps=float(parts[2]),
            source=source,
            text=f"key {key}: jog {state.segment + 1} {parts[1]} {parts[2]}",
        )
    if parts[-1] in ("segment-free", "segment-stiff"):
        return Command(
            parts[0],
            modes=(parts[1],),
            segments=(state.segment,),
            source=source,
            text=f"key {key}: {spec} {state.segment + 1}",
        )
    cmd = parse_command(spec, source)
    return dataclasses.replace(cmd, text=f"key {key}: {spec}")


# ----------------------------------------------------------------------------- task manager
def submit_text(
    manager: TaskManager, text: str, t: float | None = None, q: ArrayLike | None = None, source: str = "api"
) -> Change:
    """Parse one command line and submit it to ``manager`` at time ``t`` (s; default the
    manager's clock) with the current actuation ``q (nq,)`` (see :meth:`TaskManager.submit`).
    A parse error is logged as a rejected change, like a command the manager rejects.
    Returns the :class:`Change`."""
    try:
        cmd = parse_command(text, source)
    except ValueError as exc:
        return manager.record(
            Change(manager.t if t is None else float(t), text.strip(), source, False, str(exc), manager.modes)
        )
    return manager.submit(cmd, t, q)
