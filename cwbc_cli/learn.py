"""``cwbc make-dataset``, ``cwbc train-residual``, ``cwbc eval-model``, ``cwbc export-model``."""

from __future__ import annotations

import json

import click

from cwbc.plant import PLANT_KINDS

from .common import (
    cluster_option,
    jobs_option,
    load_robot,
    pps_option,
    progress_bar,
    robot_option,
    seed_option,
    trial_backend,
)


@click.command("make-dataset")
@click.option(
    "--plant",
    type=click.Choice(PLANT_KINDS),
    default="cosserat",
    show_default=True,
    help="What produces the backbones: the Cosserat rod 'real robot' or the kinematic model.",
)
@click.option("--n", "n", type=click.IntRange(min=1), default=5000, show_default=True, help="Number of samples.")
@seed_option("Run seed (sampling).")
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True, help="Output .npz file.")
@robot_option
@pps_option
@click.option(
    "--sampling",
    type=click.Choice(["lhs", "uniform"]),
    default="lhs",
    show_default=True,
    help="Latin hypercube or independent uniform samples inside the actuation limits.",
)
@click.option(
    "--chunks",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Split the samples into this many parts, each solved by its own plant (warm-start chain) as one "
    "task, so --jobs / --cluster can run them in parallel. 1: the single chain of earlier versions. The "
    "samples q never depend on it; Cosserat backbones may differ within the solver's tolerance.",
)
@jobs_option
@cluster_option
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def make_dataset_cmd(plant, n, seed, out, robot_path, points_per_segment, sampling, chunks, jobs, cluster, no_progress):
    """Sample actuations inside the limits and store the plant's backbones (.npz).

    The file holds q (N, nq), backbone (N, m, 3), points_per_segment and the robot
    description as TOML text (robot_toml); see cwbc.learn.dataset for the format.
    The Cosserat samples are one sequential chain (each solve warm-starts from the last),
    so --jobs and --cluster speed it up only with --chunks > 1.

    \b
    Examples:
      cwbc make-dataset --plant cosserat --n 5000 --seed 1 --out results/learn/train.npz
      cwbc make-dataset --plant cosserat --n 2000 --seed 2 --out results/learn/test.npz
      cwbc make-dataset --plant nominal --n 200 --robot robots/default.toml --pps 5 --out nominal.npz
      cwbc make-dataset --plant cosserat --n 5000 --seed 1 --chunks 16 --cluster HEAD:6379 --out train.npz
    """
    from cwbc.learn.dataset import make_dataset, save_dataset

    spec = load_robot(robot_path)
    if chunks > n:
        raise click.BadParameter(f"at most --n ({n}) chunks, got {chunks}", param_hint="--chunks")
    if chunks == 1 and (jobs != 1 or cluster is not None):
        click.echo("note: with --chunks 1 the samples are one chain in this process; --jobs/--cluster unused", err=True)
        jobs, cluster = 1, None
    with trial_backend(jobs, cluster) as backend, progress_bar(not no_progress) as progress:
        ds = make_dataset(
            spec, n, seed, plant, points_per_segment, sampling, progress=progress, chunks=chunks, jobs=backend
        )
    save_dataset(out, ds)
    click.echo(f"wrote {out}: {ds.n} samples, {ds.m} points each ({plant}, seed {seed})", err=True)


@click.command("train-residual")
@click.option("--data", "data_path", type=click.Path(dir_okay=False), required=True, help="Training dataset (.npz).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option(
    "--iterations", type=click.IntRange(min=1), default=None, help="Adam steps (default 20000; 40 with --quick)."
)
@seed_option("Run seed (split, init, batches).")
@click.option("--quick", is_flag=True, help="Tiny CI profile: 32-32 MLP, batch 32, 40 iterations.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Minibatch size (default 256).")
@click.option(
    "--lr", type=click.FloatRange(min=0, min_open=True), default=None, help="Adam learning rate (default 1e-3)."
)
@click.option(
    "--lr-schedule",
    type=click.Choice(["cosine", "constant"]),
    default=None,
    help="Learning-rate schedule (default cosine).",
)
@click.option("--hidden", default=None, help="Hidden widths of f_theta, comma-separated (default 256,256).")
@click.option(
    "--solver",
    type=click.Choice(["fixed_adams", "implicit_adams", "explicit_adams", "rk4", "midpoint", "euler"]),
    default=None,
    help="ODE solver (default fixed_adams).",
)
@click.option(
    "--ds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Largest arc-length step, m (default 0.008).",
)
@click.option(
    "--length-batching",
    type=click.Choice(["normalized", "masked"]),
    default=None,
    help="How samples of different lengths share the solver grid (default normalized).",
)
@click.option(
    "--patience",
    type=click.IntRange(min=0),
    default=None,
    help="Validations without improvement before stopping (0 = never).",
)
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch threads (default: torch's choice).")
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train_residual_cmd(
    data_path,
    out_dir,
    iterations,
    seed,
    quick,
    batch_size,
    lr,
    lr_schedule,
    hidden,
    solver,
    ds,
    length_batching,
    patience,
    threads,
    resume,
    no_progress,
):
    """Train the ANODE residual of the hybrid backbone model on a dataset.

    Writes OUT/model.pt, OUT/config.json, OUT/metrics.json (validation mean and max
    backbone error of the nominal and the hybrid model, metres), OUT/history.csv,
    OUT/learning_curve.png and OUT/checkpoint.pt (resume with --resume).

    \b
    Examples:
      cwbc train-residual --data results/learn/train.npz --out results/learn/model --iterations 12000 --threads 1
      cwbc train-residual --data small.npz --out /tmp/m --quick
      cwbc train-residual --data results/learn/train.npz --out results/learn/model --resume
    """
    from dataclasses import replace

    from cwbc.learn.dataset import load_dataset
    from cwbc.learn.train import TrainConfig, quick_config, train_residual

    cfg = quick_config(seed) if quick else TrainConfig(seed=seed)
    upd = {
        k: v
        for k, v in {
            "iterations": iterations,
            "batch_size": batch_size,
            "lr": lr,
            "lr_schedule": lr_schedule,
            "patience": patience,
        }.items()
        if v is not None
    }
    mupd = {k: v for k, v in {"solver": solver, "ds": ds, "length_batching": length_batching}.items() if v is not None}
    if hidden is not None:
        try:
            mupd["hidden"] = tuple(int(h) for h in hidden.split(","))
        except ValueError:
            raise click.BadParameter(
                f"expected comma-separated integers, got {hidden!r}", param_hint="--hidden"
            ) from None
    import signal

    def _term(signum, frame):  # a terminated run checkpoints like Ctrl-C (the library catches it)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        cfg = replace(cfg, model=replace(cfg.model, **mupd), **upd)
        data = load_dataset(data_path)
        with progress_bar(not no_progress) as progress:
            result = train_residual(data, out_dir, cfg, resume=resume, progress=progress, threads=threads)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    v = result.metrics["validation"]
    t = result.metrics["training"]
    click.echo(
        f"validation mean backbone error: nominal {v['nominal']['mean_m'] * 1e3:.3f} mm, hybrid "
        f"{v['hybrid']['mean_m'] * 1e3:.3f} mm ({v['mean_error_ratio']:.1f}x lower); max: nominal "
        f"{v['nominal']['max_m'] * 1e3:.3f} mm, hybrid {v['hybrid']['max_m'] * 1e3:.3f} mm; "
        f"{t['iterations_run']} iterations in {t['time_s']:.0f} s; wrote {out_dir}"
    )


@click.command("eval-model")
@click.option("--model", "model_dir", type=click.Path(exists=True), required=True, help="Model folder (or model.pt).")
@click.option(
    "--data", "data_path", type=click.Path(dir_okay=False), required=True, help="Dataset (.npz) to evaluate on."
)
@click.option("--json", "as_json", is_flag=True, help="Print the errors as JSON (metres).")
def eval_model_cmd(model_dir, data_path, as_json):
    """Mean and max backbone error of the nominal and the hybrid model on a dataset.

    \b
    Examples:
      cwbc eval-model --model results/learn/model --data results/learn/test.npz
      cwbc eval-model --model results/learn/model --data results/learn/test.npz --json
    """
    from cwbc.learn.dataset import load_dataset
    from cwbc.learn.hybrid import HybridModel
    from cwbc.learn.train import evaluate_model

    try:
        model = HybridModel.load(model_dir)
        data = load_dataset(data_path, spec=model.spec)
        res = evaluate_model(model, data)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps(res, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{data_path}: {res['n_samples']} samples, {res['points_per_segment']} points/segment")
    for col in ("model", "mean (mm)", "max (mm)", "RMSE (mm)", "tip mean (mm)", "tip max (mm)"):
        table.add_column(col, justify="right")
    for name in ("nominal", "hybrid"):
        e = res[name]
        table.add_row(name, *(f"{e[k] * 1e3:.3f}" for k in ("mean_m", "max_m", "rmse_m", "tip_mean_m", "tip_max_m")))
    Console().print(table)
    click.echo(f"mean error ratio nominal/hybrid: {res['mean_error_ratio']:.2f}")


@click.command("export-model")
@click.option("--model", "model_dir", type=click.Path(exists=True), required=True, help="Model folder (or model.pt).")
@click.option(
    "--mode",
    type=click.Choice(["naive", "l4casadi"]),
    default="naive",
    show_default=True,
    help="naive: the MLP rebuilt as a pure CasADi graph through l4casadi's naive modules; "
    "l4casadi: the TorchScript model compiled into a CasADi external (slow build).",
)
@click.option(
    "--pps",
    "points_per_segment",
    type=click.IntRange(min=1),
    default=None,
    help="Points per segment (default: as trained).",
)
@click.option(
    "--build-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Where l4casadi builds (default MODEL/l4casadi).",
)
@click.option(
    "--check",
    "n_check",
    type=click.IntRange(min=0),
    default=5,
    show_default=True,
    help="Compare CasADi and torch (values and Jacobians) at this many random q.",
)
def export_model_cmd(model_dir, mode, points_per_segment, build_dir, n_check):
    """Build the symbolic hybrid backbone and its exact Jacobian as casadi.Functions and
    check them against torch.

    \b
    Examples:
      cwbc export-model --model results/learn/model
      cwbc export-model --model results/learn/model --mode l4casadi --check 3
    """
    from pathlib import Path

    from cwbc.learn.export import check_export, export_symbolic
    from cwbc.learn.hybrid import HybridModel

    if build_dir is None and mode == "l4casadi":
        base = Path(model_dir)
        build_dir = (base if base.is_dir() else base.parent) / "l4casadi"
    try:
        model = HybridModel.load(model_dir)
        sym = export_symbolic(model, points_per_segment, mode=mode, build_dir=build_dir)
        rep = check_export(model, sym, n=n_check, seed=0)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(json.dumps(rep, indent=2))
