"""The ``cwbc`` command: a thin click group; every command parses options, builds a config
and calls one library function."""

from __future__ import annotations

import logging

import click
from rich.console import Console
from rich.logging import RichHandler

from .broncho import broncho
from .compare import compare_cmd, train_policy_cmd
from .control import control_cmd
from .hardware import collect_dataset_cmd, emulate_robot_cmd, replay_cmd, run_robot_cmd
from .learn import eval_model_cmd, export_model_cmd, make_dataset_cmd, train_residual_cmd
from .model_cmds import bench, demo, model
from .reproduce import reproduce_cmd
from .simulate import simulate
from .sweep import sweep


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cwbc")
@click.option("-v", "--verbose", count=True, help="Show the library's log: -v for info, -vv for debug messages.")
def cli(verbose: int) -> None:
    """cwbc -- continuum whole-body control.

    Model, learn, simulate and control a tendon-driven continuum robot by its
    whole shape.  Run `cwbc COMMAND --help` for the options and examples of
    each command.
    """
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    handler = RichHandler(console=Console(stderr=True), show_path=False)  # the log on stderr, results on stdout
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", handlers=[handler])
    logging.getLogger("cwbc").setLevel(level)


cli.add_command(model)
cli.add_command(run_robot_cmd)
cli.add_command(emulate_robot_cmd)
cli.add_command(collect_dataset_cmd)
cli.add_command(replay_cmd)
cli.add_command(bench)
cli.add_command(demo)
cli.add_command(simulate)
cli.add_command(compare_cmd)
cli.add_command(train_policy_cmd)
cli.add_command(control_cmd)
cli.add_command(make_dataset_cmd)
cli.add_command(train_residual_cmd)
cli.add_command(eval_model_cmd)
cli.add_command(export_model_cmd)
cli.add_command(broncho)
cli.add_command(reproduce_cmd)
cli.add_command(sweep)


if __name__ == "__main__":  # pragma: no cover
    cli()
