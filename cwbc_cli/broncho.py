"""``cwbc broncho``: the bronchoscopy application (see :mod:`cwbc.broncho`)."""

from __future__ import annotations

import click


@click.group("broncho")
def broncho() -> None:
    """Bronchoscopy application: the airway phantom (and, later, navigation trials)."""


@broncho.command("phantom")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Seed of the randomized tree (default: the nominal literature tree).")
@click.option("--scale", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Phantom / human length ratio (default 5.0: the paper's 17 mm robot enters segmental bronchi).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for phantom.json and phantom.png.")
def phantom_cmd(seed: int | None, scale: float | None, out_dir: str) -> None:
    """Write a procedural bronchial-tree phantom: DIR/phantom.json (branches with centreline
    points and radii, the 18 segmental targets, the scale; metres) and DIR/phantom.png.

    \b
    Examples:
      cwbc broncho phantom --out results/phantom
      cwbc broncho phantom --seed 3 --out results/phantom-3
      cwbc broncho phantom --seed 3 --scale 4 --out results/phantom-small
    """
    from cwbc.broncho.airway import PhantomConfig, export_phantom

    try:
        cfg = PhantomConfig() if scale is None else PhantomConfig(scale=scale)
        paths = export_phantom(out_dir, seed=seed, config=cfg)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {paths['json']} and {paths['png']}")
