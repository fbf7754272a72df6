"""``cwbc sweep``: a grid of simulate or broncho set-ups, resumable, one table per metric and a
paired comparison (see :mod:`cwbc.sweep`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import cluster_option, jobs_option, progress_bar, quiet_option, trial_backend


class _SweepGroup(click.Group):
    """``cwbc sweep SPEC.toml ...`` runs a spec; ``cwbc sweep compare|status ...`` the subcommands."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


@click.group("sweep", cls=_SweepGroup)
def sweep() -> None:
    """Judge a change across every set-up at once: run a grid of seeds, phantoms, scenarios, plants
    and settings (a TOML spec) as one pool of trials, resumable, and summarize it in one table per
    metric and a paired comparison trial by trial.

    \b
    Examples:
      cwbc sweep examples/sweeps/tiny.toml --out results/sweep-tiny
      cwbc sweep examples/sweeps/broncho.toml --out results/sweep-broncho --jobs 2
      cwbc sweep status examples/sweeps/tiny.toml --out results/sweep-tiny
      cwbc sweep table results/sweep-broncho
      cwbc sweep compare results/sweep-before results/sweep-after --out results/sweep-diff

    See docs/howto/sweep.md for the spec format and how to read the tables.
    """


def _load(spec_path: str):
    from cwbc.sweep import load_spec

    try:
        return load_spec(spec_path)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="SPEC") from None


@sweep.command("run")
@click.argument("spec_path", metavar="SPEC", type=click.Path(dir_okay=False))
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Result folder (resumed if it exists)."
)
@jobs_option
@cluster_option
@quiet_option
def run_cmd(spec_path: str, out_dir: str, jobs: int, cluster: str | None, quiet: bool) -> None:
    """Run every trial of SPEC not yet stored in OUT, then write OUT/tables.md (one table per metric:
    mean, spread and counts per cell; also tables.json and tables/<metric>.csv in SI units) and,
    when SPEC has a [compare] table, OUT/paired.md and paired.json (b against a, trial by trial).
    Each finished trial is stored at once as OUT/trials/<key>.json: a second call runs only the
    missing ones.

    \b
    Examples:
      cwbc sweep examples/sweeps/tiny.toml --out results/sweep-tiny
      cwbc sweep run examples/sweeps/tiny.toml --out results/sweep-tiny --jobs 2
      cwbc sweep examples/sweeps/broncho.toml --out results/sweep-broncho --cluster local
    """
    from cwbc.sweep import run_sweep

    spec = _load(spec_path)
    kept = f"they are stored in {out_dir}/trials: run the same command to resume"
    try:
        with trial_backend(jobs, cluster, kept) as backend, progress_bar(not quiet) as progress:
            res = run_sweep(spec, out_dir, jobs=backend, progress=progress)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    except KeyboardInterrupt:
        from cwbc.sweep import plan_status

        s = plan_status(spec, out_dir)
        click.echo(
            f"interrupted: {s['stored']} of {s['trials']} trial(s) stored in {out_dir}; run the same command to resume",
            err=True,
        )
        raise SystemExit(130) from None
    out = Path(out_dir)
    click.echo(
        f"{len(spec.cells)} cell(s), {res['ran'] + res['reused']} distinct trial(s): ran {res['ran']}, "
        f"reused {res['reused']} stored; tables in {out / 'tables.md'}"
    )
    if res["paired"] is not None:
        from cwbc.sweep import paired_markdown

        click.echo(paired_markdown(res["paired"]))
        click.echo(f"paired comparison in {out / 'paired.md'}")


@sweep.command("status")
@click.argument("spec_path", metavar="SPEC", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Result folder.")
def status_cmd(spec_path: str, out_dir: str) -> None:
    """Say how many trials of SPEC are already stored in OUT and how many a run would start
    (runs nothing).

    \b
    Example:
      cwbc sweep status examples/sweeps/tiny.toml --out results/sweep-tiny
    """
    from cwbc.sweep import plan_status

    spec = _load(spec_path)
    s = plan_status(spec, out_dir)
    click.echo(f"{s['cells']} cell(s), {s['trials']} distinct trial(s): {s['stored']} stored, {s['to_run']} to run")


@sweep.command("table")
@click.argument("out_dir", metavar="DIR", type=click.Path(file_okay=False, exists=True))
def table_cmd(out_dir: str) -> None:
    """Rewrite DIR/tables.md (and paired.md) from the trials stored in DIR so far, running nothing:
    the state of a sweep that is still running or was stopped part way.

    \b
    Example:
      cwbc sweep table results/sweep-broncho
    """
    from cwbc.sweep import tables_from_dir

    try:
        res = tables_from_dir(out_dir)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{res['stored']} of {res['trials']} trial(s) stored; tables in {Path(out_dir) / 'tables.md'}")
    if res["paired"] is not None:
        from cwbc.sweep import paired_markdown

        click.echo(paired_markdown(res["paired"]))


def _tolerances(items: tuple[str, ...]) -> dict[str, float]:
    out = {}
    for it in items:
        name, sep, val = it.partition("=")
        try:
            v = float(val)
        except ValueError:
            v = -1.0
        if not sep or not name or v < 0:
            raise click.BadParameter(
                f"expected METRIC=VALUE with a value >= 0 (SI units), got {it!r}", param_hint="--tol"
            )
        out[name.strip()] = v
    return out


@sweep.command("compare")
@click.argument("dir_a", type=click.Path(file_okay=False, exists=True))
@click.argument("dir_b", type=click.Path(file_okay=False, exists=True))
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), default=None, help="Write paired.json and paired.md here."
)
@click.option(
    "--tol",
    "tol",
    multiple=True,
    metavar="METRIC=VALUE",
    help="Tie tolerance of a metric in SI units (repeatable), e.g. --tol tip_rmse_m=1e-4.",
)
def compare_cmd(dir_a: str, dir_b: str, out_dir: str | None, tol: tuple[str, ...]) -> None:
    """Compare two sweep folders trial by trial: trials with the same grid coordinates (seed,
    set-up, arm) and trial id pair up; prints wins / losses / ties of DIR_B against DIR_A per metric
    and the paired test's p-value (Wilcoxon signed-rank; sign test for success flags).  Two
    `cwbc broncho navigate` or `cwbc broncho study` folders pair the same way, on (run, target,
    ensemble copy), with the commit and machine of each side.

    \b
    Example (the same spec before and after a change of the code):
      cwbc sweep examples/sweeps/tiny.toml --out results/sweep-before
      ... change the code ...
      cwbc sweep examples/sweeps/tiny.toml --out results/sweep-after
      cwbc sweep compare results/sweep-before results/sweep-after --out results/sweep-diff
    The same study on two machines:
      cwbc sweep compare results/broncho-ens results/broncho-ens-other --out results/broncho-diff
    """
    from cwbc.sweep import compare_dirs, paired_markdown, write_paired

    try:
        res = compare_dirs(dir_a, dir_b, _tolerances(tol))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(paired_markdown(res))
    if out_dir is not None:
        paths = write_paired(out_dir, res)
        click.echo(f"wrote {paths[0]} and {paths[1]}")
