"""Option parsing and terminal output shared by the commands."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import click
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from cwbc import RobotSpec


def load_robot(path: str | None) -> RobotSpec:
    """``--robot FILE`` -> RobotSpec (default: the paper's robot); errors become click errors."""
    if path is None:
        return RobotSpec.default()
    try:
        return RobotSpec.from_toml(Path(path))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--robot") from None


def jobs_option(f):
    """``--jobs N``: worker processes of :func:`cwbc.experiment.run_map` (-1: every core)."""
    return click.option(
        "--jobs",
        type=int,
        default=1,
        show_default=True,
        help="Parallel processes (-1: all cores); results do not depend on it.",
    )(f)


def robot_option(f):
    return click.option(
        "--robot",
        "robot_path",
        type=click.Path(dir_okay=False),
        default=None,
        help="Robot description TOML (default: the paper's 3-segment robot, robots/default.toml).",
    )(f)


def parse_vector(text: str, n: int, name: str) -> list[float]:
    """Parse ``"0,0.01,0"`` into n floats or raise a click error naming ``name``."""
    parts = [p for p in text.replace(" ", ",").split(",") if p != ""]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise click.BadParameter(
            f"expected {n} comma-separated numbers (metres), got {text!r}", param_hint=name
        ) from None
    if len(vals) != n:
        raise click.BadParameter(
            f"expected {n} comma-separated numbers ([dL, c1, c2] per segment), got {len(vals)}", param_hint=name
        )
    return vals


class ProgressBar:
    """A rich progress bar that the library drives through ``progress(done, total, label, info)``
    (:class:`cwbc.experiment.ProgressCallback`): one bar per label, advanced as work finishes."""

    def __init__(self, bar: Progress) -> None:
        self._bar = bar
        self._tasks: dict[str, TaskID] = {}

    def __call__(self, done: int, total: int, label: str, info: str = "") -> None:
        task = self._tasks.get(label)
        if task is None:
            task = self._tasks[label] = self._bar.add_task(label, total=total, info="")
        self._bar.update(task, completed=done, total=total, info=info)


@contextlib.contextmanager
def progress_bar(enabled: bool = True) -> Iterator[ProgressBar | None]:
    """``with progress_bar(not quiet) as progress: library_call(..., progress=progress)``;
    yields None (no bar) when not enabled."""
    if not enabled:
        yield None
        return
    with Progress(
        TextColumn("[bold]{task.description}[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    ) as bar:
        yield ProgressBar(bar)
