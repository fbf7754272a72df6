"""Option parsing and terminal output shared by the commands."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource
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
from cwbc.plant import PLANT_KINDS
from cwbc.sim.config import DEFAULT_FEEDBACK_GAIN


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


def cluster_option(f):
    """``--cluster ADDRESS``: run the trials as Ray tasks (:class:`cwbc.cluster.RayBackend`)."""
    return click.option(
        "--cluster",
        metavar="ADDRESS",
        default=None,
        help="Run the trials on a Ray cluster: 'local' (a private Ray on this machine with --jobs CPUs, "
        "default all cores), HOST:PORT (join a cluster started with `ray start --head --port PORT`) or "
        "ray://HOST:10001 (the Ray client). The driver writes every file; results are those of --jobs 1. "
        "See docs/howto/cluster.md.",
    )(f)


@contextlib.contextmanager
def trial_backend(jobs: int, cluster: str | None, kept: str = "") -> Iterator[Any]:
    """``with trial_backend(jobs, cluster, kept) as backend: library_call(..., jobs=backend)``.

    The backend of ``--jobs`` / ``--cluster`` (with ``--cluster local`` and no ``--jobs``: every
    core), connected before any work so that a bad or unreachable address is a clear error;
    a cluster it started is shut down afterwards.  Ctrl-C (:class:`cwbc.experiment.PartialResults`)
    ends the command with exit code 130 and a line saying how many tasks finished and ``kept``
    (where the library wrote them)."""
    from cwbc.experiment import PartialResults, get_backend

    ctx = click.get_current_context(silent=True)
    if cluster is not None and ctx is not None and ctx.get_parameter_source("jobs") is ParameterSource.DEFAULT:
        jobs = -1
    try:
        backend = get_backend(jobs, cluster)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--cluster" if cluster is not None else "--jobs") from None
    try:
        connect = getattr(backend, "connect", None)
        if connect is not None:
            try:
                connect()
            except ConnectionError as exc:
                raise click.ClickException(str(exc)) from None
        yield backend
    except PartialResults as exc:
        click.echo(
            f"interrupted: {len(exc.results)} of {exc.total} task(s) of {exc.label} had finished"
            + (f"; {kept}" if kept and exc.results else "")
            + "; the others were cancelled",
            err=True,
        )
        raise SystemExit(130) from None
    finally:
        close = getattr(backend, "close", None)
        if close is not None:
            close()


def seed_option(help: str):
    """``--seed N``: an integer >= 0, default 0; ``help`` says what it seeds."""
    return click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help=help)


def baud_option(help: str = "Baud rate."):
    """``--baud N``: the serial port's baud rate (default 115200); ``help`` says when it applies."""
    return click.option("--baud", type=click.IntRange(min=1), default=115200, show_default=True, help=help)


#: ``--quiet``: no progress bar.
quiet_option = click.option("--quiet", is_flag=True, help="No progress bar.")

#: ``--pps N`` (``points_per_segment``): backbone points per segment, default 10.
pps_option = click.option(
    "--pps",
    "points_per_segment",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="Backbone points per segment.",
)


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


def plant_model_options(f):
    """The robot the trials run on and the model the controllers plan with, shared by ``cwbc
    simulate`` and ``cwbc compare``: ``--plant --lag-ms --model --shape-feedback --feedback-gain
    --sensor-noise-mm`` (read them back with :func:`plant_model_settings`)."""
    options = [
        click.option(
            "--plant",
            "plant_kind",
            type=click.Choice(PLANT_KINDS),
            default="nominal",
            show_default=True,
            help="The simulated robot: the kinematic model, or the Cosserat rod of the robot file's [plant] table.",
        ),
        click.option(
            "--lag-ms",
            type=click.FloatRange(min=0, min_open=True),
            default=None,
            help="First-order actuator lag time constant in ms (default: none).",
        ),
        click.option(
            "--model",
            "model_path",
            type=click.Path(exists=True),
            default=None,
            help="Trained residual model folder (cwbc train-residual --out DIR): the controllers plan with the "
            "learned hybrid instead of the kinematic model (MPPI through cwbc.learn.FastHybrid, the gradient MPC through its "
            "CasADi export).",
        ),
        click.option(
            "--shape-feedback",
            is_flag=True,
            help="Whole-shape feedback: MPPI plans with its model corrected by the measured offset of every "
            "backbone point (offset-free MPC's constant-disturbance estimate).",
        ),
        click.option(
            "--feedback-gain",
            type=click.FloatRange(min=0, max=1, min_open=True),
            default=DEFAULT_FEEDBACK_GAIN,
            show_default=True,
            help="With --shape-feedback: weight of a new shape measurement in the offset estimate (1: the last "
            "one only).",
        ),
        click.option(
            "--sensor-noise-mm",
            type=click.FloatRange(min=0, max=10),
            default=None,
            help="Shape sensor noise, standard deviation per point and axis in mm (default 0; seen only with "
            "--shape-feedback).",
        ),
    ]
    for opt in reversed(options):
        f = opt(f)
    return f


def plant_model_settings(kw: dict) -> dict:
    """Pop the :func:`plant_model_options` from a command's keyword arguments: returns
    ``plant_factory`` (a :class:`cwbc.plant.PlantFactory`), ``model_path``, ``shape_feedback``,
    ``feedback_gain`` and ``sensor_noise`` (m)."""
    from cwbc.plant import PlantFactory

    lag_ms = kw.pop("lag_ms")
    noise_mm = kw.pop("sensor_noise_mm")
    return {
        "plant_factory": PlantFactory(kw.pop("plant_kind"), None if lag_ms is None else lag_ms / 1e3),
        "model_path": kw.pop("model_path"),
        "shape_feedback": bool(kw.pop("shape_feedback")),
        "feedback_gain": float(kw.pop("feedback_gain")),
        "sensor_noise": None if noise_mm is None else noise_mm / 1e3,
    }
