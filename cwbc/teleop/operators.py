"""Operators: where tele-operation commands come from, all behind one interface.

Every operator has ``poll(t) -> list[Command]`` (the commands due at time ``t`` seconds since
the start, oldest first), ``close()`` and a ``name``.  The commands are
:class:`cwbc.control.Command` objects: jogs of the virtual robot and task-manager
changes alike, so the tele-operation loop handles a keyboard, a script and a JSON stream the
same way.

* :class:`ScriptOperator` -- a command file: one ``TIME COMMAND`` per line (seconds, command
  text of :func:`cwbc.teleop.commands.parse_command`), ``#`` comments; reproducible.
* :class:`RandomOperator` -- a random operator model for trials (its parameters in the class
  docstring), drawn from an explicit Generator; it produces a script.
* :class:`JsonLinesOperator` -- JSON objects, one per line, from a text stream (stdin) read on
  a background thread; an optional ``"t"`` schedules a command, otherwise it applies at once.
* :class:`KeyboardOperator` -- key presses from a terminal (cbreak mode, non-blocking), mapped
  through :data:`cwbc.teleop.commands.KEYMAP`.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import termios
import threading
import tty
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TextIO, runtime_checkable

import numpy as np

from ..control import Command
from ..robot import RobotSpec
from .commands import KeyState, command_from_json, key_command, parse_command

__all__ = [
    "Operator",
    "ScriptOperator",
    "RandomOperator",
    "RandomOperatorModel",
    "JsonLinesOperator",
    "KeyboardOperator",
    "parse_script",
]


@runtime_checkable
class Operator(Protocol):
    name: str

    def poll(self, t: float) -> list[Command]: ...

    def close(self) -> None: ...


def parse_script(text: str, source: str = "script") -> list[tuple[float, Command]]:
    """Parse a command script: ``TIME COMMAND`` per line (time in s, non-decreasing), ``#``
    comments, blank lines ignored.  ``ValueError`` naming the line."""
    out: list[tuple[float, Command]] = []
    last = 0.0
    for i, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        head, _, rest = body.partition(" ")
        try:
            t = float(head)
        except ValueError:
            raise ValueError(
                f"{source} line {i}: expected 'TIME COMMAND' (time in seconds first), got {line.strip()!r}"
            ) from None
        if not np.isfinite(t) or t < 0:
            raise ValueError(f"{source} line {i}: time must be >= 0 s, got {head}")
        if t < last:
            raise ValueError(f"{source} line {i}: times must not decrease ({t} s after {last} s)")
        last = t
        try:
            cmd = parse_command(rest, source)
        except ValueError as exc:
            raise ValueError(f"{source} line {i}: {exc}") from None
        if cmd.action != "noop":
            out.append((t, cmd))
    return out


class _Timed:
    """Commands with times, released by ``poll(t)`` once ``t`` reaches them."""

    def __init__(self, items: Sequence[tuple[float, Command]]) -> None:
        self.items = sorted(items, key=lambda x: x[0])
        self._i = 0

    def poll(self, t: float) -> list[Command]:
        out = []
        while self._i < len(self.items) and self.items[self._i][0] <= t + 1e-9:
            out.append(self.items[self._i][1])
            self._i += 1
        return out

    def rewind(self) -> None:
        self._i = 0

    @property
    def last_time(self) -> float:
        return self.items[-1][0] if self.items else 0.0

    def close(self) -> None:
        pass


class ScriptOperator(_Timed):
    """Commands from a script file (or text with ``text=``); see :func:`parse_script`."""

    def __init__(self, path: str | os.PathLike[str] | None = None, text: str | None = None) -> None:
        if (path is None) == (text is None):
            raise ValueError("give a script path or its text, not both")
        if path is not None:
            try:
                text = Path(path).read_text(encoding="utf-8")
            except FileNotFoundError:
                raise ValueError(f"script {path} does not exist") from None
            self.name = f"script:{path}"
            src = str(path)
        else:
            self.name = "script"
            src = "script"
        super().__init__(parse_script(text, src))  # type: ignore[arg-type]  # text: read from path, or given
        self.text = text

    def without_modes(self) -> ScriptOperator:
        """The same script with every task-manager command removed (a balanced baseline)."""
        op = ScriptOperator.__new__(ScriptOperator)
        _Timed.__init__(op, [(t, c) for t, c in self.items if not c.for_manager])
        op.name = self.name + " (modes removed)"
        op.text = self.text
        return op


@dataclass(frozen=True)
class RandomOperatorModel:
    """Parameters of the random operator (ranges are drawn once per trial, uniformly).

    The operator makes *strokes*: holds one key (one segment, one axis, one sign) for a number
    of presses at a press rate, then pauses.  Press rates of 4-12 Hz span deliberate tapping to
    keyboard auto-repeat; 2-12 presses per stroke and 0.1-0.8 s pauses give trials from a few
    long smooth bends to many short abrupt ones (so their command complexity differs).  Bends
    (c1, c2) are 80 % of strokes, extensions 20 %.  The sign is chosen to stay inside
    ``stay_fraction`` of every actuation range (the operator sees the virtual robot).  The last
    ``hold_end`` seconds are idle (the operator lets go; the final errors are measured there).
    """

    press_rate_hz: tuple[float, float] = (4.0, 12.0)
    presses_per_stroke: tuple[int, int] = (2, 12)
    pause_s: tuple[float, float] = (0.1, 0.8)
    p_extend: float = 0.2
    stay_fraction: float = 0.7
    start_s: float = 0.5
    hold_end: float = 1.5
    jog_c: float = 5e-4
    jog_dl: float = 1e-3


class RandomOperator(_Timed):
    """A random operator for trials: a timed jog script drawn from ``rng`` (see
    :class:`RandomOperatorModel`).  ``duration`` s is the trial length."""

    def __init__(
        self,
        spec: RobotSpec,
        rng: np.random.Generator,
        duration: float,
        model: RandomOperatorModel = RandomOperatorModel(),
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        m = model
        rate = rng.uniform(*m.press_rate_hz)
        n_hi = int(rng.integers(m.presses_per_stroke[0] + 1, m.presses_per_stroke[1] + 1))
        self.params = {"press_rate_hz": float(rate), "max_presses_per_stroke": n_hi}
        target = spec.zero()
        lo = spec.q_min * m.stay_fraction
        hi = spec.q_max * m.stay_fraction
        items: list[tuple[float, Command]] = []
        t = m.start_s
        t_stop = duration - m.hold_end
        while t < t_stop:
            seg = int(rng.integers(spec.n_segments))
            axis = 0 if rng.random() < m.p_extend else int(rng.integers(1, 3))
            j = 3 * seg + axis
            step = m.jog_dl if axis == 0 else m.jog_c
            n = int(rng.integers(m.presses_per_stroke[0], n_hi + 1))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            if not (lo[j] <= target[j] + sign * n * step <= hi[j]):
                sign = -sign
            for _ in range(n):
                if t >= t_stop:
                    break
                if lo[j] <= target[j] + sign * step <= hi[j]:
                    target[j] += sign * step
                    items.append((round(t, 6), Command("jog", segment=seg, axis=axis, steps=sign, source="random")))
                t += 1.0 / rate
            t += rng.uniform(*m.pause_s)
        super().__init__(items)
        self.name = "random"
        self.model = m

    def script(self) -> str:
        """The drawn commands as script text (:class:`ScriptOperator` replays it)."""
        return "".join(f"{t:.3f} {c.describe()}\n" for t, c in self.items)


class JsonLinesOperator:
    """Commands as JSON lines from a text stream (default: stdin), read on a daemon thread.

    A line with ``"t"`` is applied once the loop's time reaches it; without, at the next poll.
    Malformed lines become *rejected* entries in :attr:`errors` (with the line number), never
    exceptions in the control loop.  ``{"cmd": "quit"}`` or the end of the stream (when
    ``quit_on_eof``) ends the session.
    """

    def __init__(self, stream: TextIO | None = None, quit_on_eof: bool = False) -> None:
        self.stream = sys.stdin if stream is None else stream
        self.name = "stdin"
        self.quit_on_eof = quit_on_eof
        self.errors: list[tuple[int, str]] = []
        self._q: queue.Queue[tuple[float | None, Command]] = queue.Queue()
        self._pending: list[tuple[float, Command]] = []
        self.eof = False
        self._thread = threading.Thread(target=self._read, name="cwbc-jsonl", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        n = 0
        try:
            for line in self.stream:
                n += 1
                if not line.strip():
                    continue
                try:
                    self._q.put(command_from_json(line, "stdin"))
                except ValueError as exc:
                    self.errors.append((n, str(exc)))
        except (OSError, ValueError):
            pass
        self.eof = True
        if self.quit_on_eof:
            self._q.put((None, Command("quit", source="stdin", text="end of input")))

    def poll(self, t: float) -> list[Command]:
        out: list[Command] = []
        while True:
            try:
                tc, cmd = self._q.get_nowait()
            except queue.Empty:
                break
            if tc is None or tc <= t:
                out.append(cmd)
            else:
                self._pending.append((tc, cmd))
        if self._pending:
            self._pending.sort(key=lambda x: x[0])
            while self._pending and self._pending[0][0] <= t:
                out.append(self._pending.pop(0)[1])
        return out

    def take_errors(self) -> list[tuple[int, str]]:
        e, self.errors = self.errors, []
        return e

    def close(self) -> None:
        pass


class KeyboardOperator:
    """Key presses from a terminal file descriptor (default stdin), read without blocking.

    The terminal is put in cbreak mode (keys arrive one by one, no echo) for the session and
    restored by :meth:`close`.  ``fd`` must be a tty (``ValueError`` otherwise).
    """

    def __init__(self, fd: int | None = None, n_segments: int = 9) -> None:
        self.fd = sys.stdin.fileno() if fd is None else int(fd)
        if not os.isatty(self.fd):
            raise ValueError(
                "the keyboard operator needs an interactive terminal (stdin is not a tty); "
                "use --operator script FILE or --operator stdin"
            )
        self.name = "keyboard"
        self.state = KeyState()
        self.n_segments = n_segments
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        self.keys: list[str] = []

    @property
    def segment(self) -> int:
        return self.state.segment

    def poll(self, t: float) -> list[Command]:
        out: list[Command] = []
        while True:
            r, _, _ = select.select([self.fd], [], [], 0)
            if not r:
                break
            data = os.read(self.fd, 64)
            if not data:
                out.append(Command("quit", source="keyboard", text="end of input"))
                break
            for ch in data.decode("utf-8", errors="ignore"):
                self.keys.append(ch)
                if ch == "\x03":  # Ctrl-C in cbreak mode still raises SIGINT; keep as a fallback
                    out.append(Command("quit", source="keyboard", text="key ^C"))
                    continue
                cmd = key_command(ch, self.state, "keyboard", self.n_segments)
                if cmd is not None:
                    out.append(cmd)
        return out

    def close(self) -> None:
        try:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        except termios.error:
            pass
