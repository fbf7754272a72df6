"""``cwbc compare`` (the comparison study) and ``cwbc train-policy`` (the learned baseline)."""

from __future__ import annotations

from pathlib import Path

import click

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


@click.command("compare")
@click.option(
    "--scenario",
    "scenarios",
    default="butterfly,reaching,obstacles",
    show_default=True,
    help="Comma-separated scenarios (any of cwbc simulate's, e.g. circle, butterfly, reaching, obstacles).",
)
@click.option(
    "--controllers",
    default="mppi,mpc,mppi+mpc,pd,tip-mppi,policy",
    show_default=True,
    help="Comma-separated controllers: mppi, mpc, mppi+mpc, mpc<-mppi, pd, tip-mppi, policy.",
)
@click.option(
    "--trials", type=click.IntRange(min=1), default=20, show_default=True, help="Trials per scenario and controller."
)
@seed_option("Run seed (identical trials for every controller).")
@jobs_option
@cluster_option
@click.option(
    "--duration",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Seconds per trial for every scenario (default: each scenario's own).",
)
@click.option(
    "--policy",
    "policy_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder of a trained policy (cwbc train-policy --out DIR); default: train one into OUT/policy.",
)
@click.option(
    "--mpc-model",
    type=click.Choice(["nonlinear", "linear"]),
    default="nonlinear",
    show_default=True,
    help="Model of the gradient MPC.",
)
@click.option(
    "--mpc-solver",
    type=click.Choice(["ipopt", "sqp"]),
    default="ipopt",
    show_default=True,
    help="Solver of the gradient MPC.",
)
@click.option(
    "--mpc-hessian",
    type=click.Choice(["exact", "gauss-newton"]),
    default="exact",
    show_default=True,
    help="Hessian of the gradient MPC (gauss-newton: falls back to the exact one where it does not converge).",
)
@click.option(
    "--mpc-clearance-rows",
    type=click.Choice(["points", "ks"]),
    default="points",
    show_default=True,
    help="Clearance rows of the gradient MPC: one per (step, point, obstacle), or the KS soft minimum per (step, obstacle).",
)
@plant_model_options
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="results/compare",
    show_default=True,
    help="Output folder.",
)
@robot_option
@click.option("--no-figures", is_flag=True, help="Skip the error-over-time figures.")
@quiet_option
def compare_cmd(
    scenarios,
    controllers,
    trials,
    seed,
    jobs,
    cluster,
    duration,
    policy_dir,
    mpc_model,
    mpc_solver,
    mpc_hessian,
    mpc_clearance_rows,
    out_dir,
    robot_path,
    no_figures,
    quiet,
    **plant_model,
):
    """Run every controller on identical references and seeds and tabulate them.

    Writes OUT/comparison.md, OUT/comparison.csv, OUT/comparison.json (rows, per-trial
    metrics, solver status counts, settings, the policy's training record) and
    OUT/error_<scenario>.png, and prints the Markdown table (errors in mm, times in ms).

    \b
    Examples:
      cwbc compare --trials 20 --jobs 2 --out results/compare
      cwbc compare --scenario butterfly,reaching,obstacles --controllers mppi,mpc,mppi+mpc,pd,tip-mppi,policy \\
          --trials 20 --seed 0 --policy results/policy --out results/compare
      cwbc compare --scenario reaching --controllers mpc,mpc<-mppi --mpc-solver sqp --trials 5
      cwbc compare --scenario circle,butterfly --controllers mppi,mpc --mpc-model linear --plant cosserat \\
          --lag-ms 20 --model results/learn/model --trials 10 --out results/compare-learned

    With --model every controller that plans (MPPI and the gradient MPC and their pairs) plans with the
    learned hybrid; the PD and the policy keep the kinematic model. --shape-feedback applies to mppi and
    tip-mppi; each row of the table names its plant and its model.
    """
    from cwbc.control.gradient_mpc import MPCConfig
    from cwbc.sim.compare import run_comparison

    spec = load_robot(robot_path)
    pm = plant_model_settings(plant_model)
    try:
        with trial_backend(jobs, cluster) as backend, progress_bar(not quiet) as progress:
            res = run_comparison(
                spec,
                scenarios,
                controllers,
                n_trials=trials,
                seed=seed,
                jobs=backend,
                out=Path(out_dir),
                duration=duration,
                policy_dir=policy_dir,
                plant_factory=pm["plant_factory"],
                model_path=pm["model_path"],
                shape_feedback=pm["shape_feedback"],
                feedback_gain=pm["feedback_gain"],
                sensor_noise=pm["sensor_noise"] or 0.0,
                mpc_config=MPCConfig(
                    model=mpc_model, solver=mpc_solver, hessian=mpc_hessian, clearance_rows=mpc_clearance_rows
                ),
                figures=not no_figures,
                progress=progress,
            )
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(res.markdown())
    click.echo(f"results in {out_dir}")


@click.command("train-policy")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder for the policy.")
@click.option("--iterations", type=click.IntRange(min=1), default=None, help="Adam iterations (default 10000).")
@click.option("--n-states", type=click.IntRange(min=1), default=None, help="Training set size (default 50000 pairs).")
@click.option("--batch", type=click.IntRange(min=1), default=None, help="Batch size (default 256).")
@seed_option("Training seed.")
@click.option("--obstacle", default=None, help="Static sphere for the obstacle term: x,y,z,radius in metres.")
@robot_option
@quiet_option
def train_policy_cmd(out_dir, iterations, n_states, batch, seed, obstacle, robot_path, quiet):
    """Train the learned end-to-end policy baseline through the differentiable kinematic model.

    Writes OUT/policy.pt, OUT/policy.json (settings and the training record: data size,
    samples seen, wall time, validation errors), OUT/history.csv and OUT/robot.toml.

    \b
    Examples:
      cwbc train-policy --out results/policy
      cwbc train-policy --out results/policy_small --iterations 500 --n-states 5000
      cwbc train-policy --out results/policy_obs --obstacle 0.0,0.04,0.1,0.01
    """
    from cwbc.control import PolicyConfig, train_policy

    spec = load_robot(robot_path)
    kw = {k: v for k, v in {"iterations": iterations, "n_states": n_states, "batch": batch}.items() if v is not None}
    if obstacle is not None:
        try:
            kw["obstacle"] = tuple(float(v) for v in obstacle.split(","))
        except ValueError:
            raise click.BadParameter(
                f"expected x,y,z,radius in metres, got {obstacle!r}", param_hint="--obstacle"
            ) from None
    try:
        cfg = PolicyConfig(seed=seed, **kw)
        with progress_bar(not quiet) as progress:
            pol = train_policy(spec, cfg, out=Path(out_dir), progress=progress)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    tr = pol.training
    click.echo(
        f"trained in {tr.train_time_s:.1f} s on {tr.n_states} states ({tr.samples_seen} samples seen); "
        f"one-step tip error median near/far targets: {tr.validation['one_step_tip_error_near_median_m'] * 1e3:.2f} / "
        f"{tr.validation['one_step_tip_error_far_median_m'] * 1e3:.2f} mm; policy in {out_dir}"
    )
