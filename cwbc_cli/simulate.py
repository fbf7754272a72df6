"""``cwbc simulate``: closed-loop simulation trials of a scenario (see :mod:`cwbc.sim`)."""

from __future__ import annotations

from pathlib import Path

import click

from cwbc.sim.scenarios import SCENARIO_NAMES

from .common import (
    cluster_option,
    jobs_option,
    load_robot,
    plant_model_options,
    plant_model_settings,
    progress_bar,
    quiet_option,
    robot_option,
    seed_option,
    trial_backend,
)


def _fmt(agg: dict, key: str, scale: float, digits: int) -> str:
    a = agg.get(key)
    missing = "never" if key.startswith("settling_time") else "n/a"
    if a is None or a["mean"] is None or a["n"] == 0:
        return "-" if a is None else missing
    s = f"{a['mean'] * scale:.{digits}f}±{a['std'] * scale:.{digits}f}"
    if a.get("n_nan"):
        s += f" ({a['n_nan']} {missing})"
    return s


def _print_table(results, out_dir: Path | None) -> None:
    from rich.console import Console
    from rich.table import Table

    cols = [
        ("tip RMSE (mm)", "tip_rmse_m", 1e3, 2),
        ("tip mean (mm)", "tip_mean_m", 1e3, 2),
        ("tip max (mm)", "tip_max_m", 1e3, 1),
        ("steady mean (mm)", "tip_ss_mean_m", 1e3, 3),
        ("steady max (mm)", "tip_ss_max_m", 1e3, 2),
    ]
    kinds = {r.kind for r in results}
    if "obstacles" in kinds:
        cols += [("min clearance (mm)", "min_clearance_m", 1e3, 1), ("steps < 20 mm", "clearance_violations", 1, 1)]
    if "reaching" in kinds or "teleop" in kinds:
        cols = cols[:3] + [
            ("final tip (mm)", "final_tip_error_m", 1e3, 2),
            ("final shape (mm)", "final_shape_error_m", 1e3, 2),
            ("settle tip (s)", "settling_time_tip_s", 1, 2),
            ("settle shape (s)", "settling_time_shape_s", 1, 2),
        ]
    if "teleop" in kinds:
        cols += [("command complexity C", "complexity_C", 1, 2), ("eta (1/m)", "eta", 1, 0)]
    cols += [
        ("step median (ms)", "step_time_median_s", 1e3, 2),
        ("step p95 (ms)", "step_time_p95_s", 1e3, 2),
    ]
    n = len(results[0].trials)
    table = Table(title=f"cwbc simulate: mean ± std over {n} trial(s)")
    table.add_column("scenario")
    for title, *_ in cols:
        table.add_column(title, justify="right")
    for r in results:
        table.add_row(r.scenario, *(_fmt(r.aggregate, key, s, d) for _, key, s, d in cols))
    console = Console()
    if not console.is_terminal:
        console = Console(width=160)
    console.print(table)
    for r in results:
        reach = r.summary["reachability"]
        if reach["total_unreachable_points"]:
            console.print(
                f"[yellow]{r.scenario}: {reach['total_unreachable_points']} reference point(s) in "
                f"{reach['trials_with_unreachable_points']} trial(s) are outside the reachable workspace "
                "(see 'reachability' in summary.json)[/yellow]"
            )
        else:
            console.print(f"{r.scenario}: every reference point is reachable (bounded IK within 0.2 mm)")
    if out_dir is not None:
        console.print(f"results in {out_dir}")


@click.command()
@click.option(
    "--scenario",
    type=click.Choice(SCENARIO_NAMES),
    default=None,
    help="Task to simulate (default circle; not needed with --reference).",
)
@click.option(
    "--reference",
    "reference_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Track your own tip reference: CSV with header t,x,y,z (seconds, metres).",
)
@click.option("--trials", type=click.IntRange(min=1), default=1, show_default=True, help="Trials per scenario.")
@seed_option("Run seed (trials get SeedSequence children).")
@jobs_option
@cluster_option
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Output folder (default results/<scenario>).",
)
@robot_option
@click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML with optional [mppi], [weights] and [sim] tables (MPPIConfig, CostWeights, SimConfig fields).",
)
@click.option(
    "--duration",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Run length per trial in seconds (default: the scenario's).",
)
@plant_model_options
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures and the GIF.")
@click.option("--no-gif", is_flag=True, help="Write the PNG figures but not the animated GIF.")
@quiet_option
def simulate(
    scenario,
    reference_path,
    trials,
    seed,
    jobs,
    cluster,
    out_dir,
    robot_path,
    config_path,
    duration,
    no_figures,
    no_gif,
    quiet,
    **plant_model,
):
    """Run closed-loop trials (MPPI on a simulated robot) and report honest metrics.

    Tip error is measured on the plant after each command against the reference at that
    time, including the initial approach from the straight robot.  Writes
    OUT/summary.json, OUT/trial_XXX.npz, OUT/robot.toml and figures; prints a table
    (errors in mm, times in ms or s as the column says).

    \b
    Examples:
      cwbc simulate --scenario circle --trials 5 --out results/circle
      cwbc simulate --scenario all-tracking --trials 50 --seed 0 --jobs 2 --out results/table1
      cwbc simulate --scenario obstacles --trials 10 --jobs 2 --no-gif
      cwbc simulate --scenario circle --trials 50 --cluster HEAD:6379 --out results/circle50
      cwbc simulate --scenario reaching --trials 20 --config mppi.toml
      cwbc simulate --reference my_path.csv --out results/mine
      cwbc simulate --scenario helix --duration 4 --no-figures --robot robots/default.toml
      cwbc simulate --scenario circle --plant cosserat --lag-ms 30 --trials 5
      cwbc simulate --scenario circle --plant cosserat --model results/learn/model --trials 5
      cwbc simulate --scenario circle --plant cosserat --lag-ms 20 --shape-feedback --sensor-noise-mm 0.1
    """
    from cwbc.sim import file_scenario, load_config_file
    from cwbc.sim import simulate as run

    if reference_path is not None and scenario is not None:
        raise click.UsageError("give either --scenario or --reference, not both")
    spec = load_robot(robot_path)
    pm = plant_model_settings(plant_model)
    model_path, shape_feedback = pm["model_path"], pm["shape_feedback"]
    try:
        factory, sim_config = load_config_file(config_path, {"duration": duration, "sensor_noise": pm["sensor_noise"]})
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--config") from None
    if model_path is not None or shape_feedback:
        from cwbc.sim import MPPIFactory

        try:
            factory = MPPIFactory(
                factory.config,
                factory.weights,
                model_path=model_path,
                shape_feedback=shape_feedback,
                feedback_gain=pm["feedback_gain"],
            )
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--model") from None
    if reference_path is not None:
        try:
            target = file_scenario(reference_path)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--reference") from None
        name = "file"
    else:
        target = name = scenario or "circle"
    out = Path(out_dir) if out_dir is not None else Path("results") / name
    try:
        with trial_backend(jobs, cluster, f"they are in {out}") as backend, progress_bar(not quiet) as progress:
            results = run(
                spec,
                target,
                factory,
                n_trials=trials,
                seed=seed,
                jobs=backend,
                config=sim_config,
                out=out,
                plant_factory=pm["plant_factory"],
                figures=not no_figures,
                progress=progress,
                gif=not no_gif,
            )
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    _print_table(results, out)
