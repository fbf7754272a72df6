"""``cwbc model``, ``cwbc bench model`` and ``cwbc demo``."""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from .common import load_robot, parse_vector, pps_option, robot_option


@click.command()
@click.option(
    "--q",
    "q_text",
    default=None,
    help="Actuation, comma-separated [dL, c1, c2] per segment in metres (default: straight robot).",
)
@robot_option
@pps_option
@click.option(
    "--method",
    type=click.Choice(["closed-form", "ode"]),
    default="closed-form",
    show_default=True,
    help="Backbone model.",
)
@click.option(
    "--ds",
    type=click.FloatRange(min=0, min_open=True),
    default=1e-3,
    show_default=True,
    help="ODE step in metres (--method ode).",
)
@click.option("--png", type=click.Path(dir_okay=False), default=None, help="Save a figure of the shape to this PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print tip and backbone as JSON (metres) instead of a table.")
@click.option(
    "--allow-outside-limits", is_flag=True, help="Evaluate q even if it is outside the robot's actuation limits."
)
def model(q_text, robot_path, points_per_segment, method, ds, png, as_json, allow_outside_limits):
    """Evaluate the backbone model for one actuation vector.

    \b
    Examples:
      cwbc model --q "0,0.01,0, 0,0,0.01, 0.01,0,0"
      cwbc model --q "0,0.01,0,0,0,0,0,0,0" --method ode --png shape.png
      cwbc model --robot robots/default.toml --json
    """
    from cwbc import backbone

    spec = load_robot(robot_path)
    q = np.zeros(spec.nq) if q_text is None else np.array(parse_vector(q_text, spec.nq, "--q"))
    try:
        q = spec.validate_q(q, "--q") if allow_outside_limits else spec.check(q, "--q")
    except ValueError as exc:
        raise click.BadParameter(
            f"{exc} (pass --allow-outside-limits to evaluate it anyway)", param_hint="--q"
        ) from None
    pts = backbone(spec, q, points_per_segment, method=method, ds=ds)
    if as_json:
        click.echo(json.dumps({"q": q.tolist(), "tip": pts[-1].tolist(), "backbone": pts.tolist(), "units": "m"}))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{spec.name}: backbone ({method}), mm")
        for col in ("point", "segment", "x (mm)", "y (mm)", "z (mm)"):
            table.add_column(col, justify="right")
        for k, p in enumerate(pts):
            seg = k // points_per_segment + 1
            name = "tip" if k == len(pts) - 1 else str(k + 1)
            table.add_row(name, str(seg), *(f"{v * 1e3:8.3f}" for v in p))
        Console().print(table)
    if png:
        from cwbc.model.plot import plot_backbones

        plot_backbones(spec, q[None], png, labels=[f"q = [{', '.join(f'{v:g}' for v in q)}]"])
        click.echo(f"wrote {png}", err=True)


@click.group()
def bench() -> None:
    """Timing tables (medians; see benchmarks/ for the scripts)."""


@bench.command("model")
@robot_option
@pps_option
@click.option("--repeats", type=click.IntRange(min=3), default=30, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Also write the rows as JSON.")
def bench_model(robot_path, points_per_segment, repeats, json_path):
    """Time the backbone models and Jacobians against the project's targets.

    \b
    Examples:
      cwbc bench model
      OMP_NUM_THREADS=1 cwbc bench model --repeats 100 --json bench.json
    """
    from rich.console import Console
    from rich.table import Table

    from cwbc.io import write_text_atomic
    from cwbc.model.bench import benchmark_model

    spec = load_robot(robot_path)
    rows = benchmark_model(spec, points_per_segment, repeats)
    table = Table(title=f"cwbc model timings ({spec.name}), median of {repeats}")
    for col in ("case", "batch", "median (ms)", "p90 (ms)", "target (ms)", "ok"):
        table.add_column(col, justify="right" if col != "case" else "left")
    for r in rows:
        tgt = r["target_ms"]
        ok = "" if tgt is None else ("yes" if r["median_ms"] <= tgt else "NO")
        table.add_row(
            r["case"],
            f"{r['batch']:,}",
            f"{r['median_ms']:.4f}",
            f"{r['p90_ms']:.4f}",
            "" if tgt is None else f"{tgt:g}",
            ok,
        )
    Console().print(table)
    if json_path:
        write_text_atomic(json_path, json.dumps(rows, indent=2))


@click.command()
@click.option(
    "--out", type=click.Path(file_okay=False), default="results/demo", show_default=True, help="Output folder."
)
@robot_option
def demo(out, robot_path):
    """A tour of the backbone model: shapes, closed form vs ODE, Jacobians, a figure.

    \b
    Example:
      cwbc demo --out results/demo
    """
    from cwbc.model.demo import run_model_demo

    spec = load_robot(robot_path)
    run_model_demo(spec, Path(out), echo=click.echo)
