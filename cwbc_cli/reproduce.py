"""``cwbc reproduce NAME``: regenerate a results page of ``docs/results/`` from one command.

A recipe is a list of rows; each row is one ``cwbc simulate`` command line, run here in this
process exactly as a user would type it (the page prints it).  Every row of a page is run from
the same commit in the same call, so no table mixes code versions; the page names that commit,
whether the tree had changes, the machine and the library versions (``cwbc.experiment.provenance``).
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from cwbc.io import write_json_atomic, write_text_atomic

__all__ = ["reproduce_cmd", "RECIPES"]

TRACKING = ("circle", "curvy-edge", "ellipse", "butterfly", "helix")
# the paper's Table I (simulation): RMSE and mean tip error per trajectory, mm
PAPER_RMSE = {"circle": 5.6, "curvy-edge": 6.1, "ellipse": 5.9, "butterfly": 7.8, "helix": 5.2}
PAPER_MEAN = {"circle": 2.3, "curvy-edge": 3.2, "ellipse": 2.5, "butterfly": 3.3, "helix": 2.5}
IDEAL = "nominal = the controller's model"
REALISTIC = "Cosserat rod, 20 ms lag"
NOISY = "Cosserat rod, 20 ms lag, 0.5 mm shape-sensor noise"
COSSERAT = ("--plant", "cosserat", "--lag-ms", "20")
FEEDBACK = ("--shape-feedback", "--sensor-noise-mm", "0.5")


@dataclass(frozen=True)
class Row:
    """One line of a table: what it is, on which plant, with which model, and its arguments
    (added to ``cwbc simulate --scenario S --trials N --seed 0 --jobs J --out DIR``)."""

    key: str
    method: str
    plant: str
    model: str
    args: tuple[str, ...] = ()
    needs_model: bool = False


@dataclass(frozen=True)
class Recipe:
    """A results page: its rows, the tasks every row runs (``scenarios``: one command per row
    and entry; for ``compare`` one entry holds the comma-separated scenarios), the command the
    rows are (``simulate`` or ``compare``) and how the page is drawn from their summaries."""

    title: str
    intro: str
    scenarios: tuple[str, ...]
    rows: tuple[Row, ...]
    render: Callable[[Recipe, dict[str, dict[str, Any]], int], list[str]] = field(repr=False)
    command: str = "simulate"
    page: str | None = None  # the file under docs/results/ (default: the recipe's name)


def _rows(model_rows: bool = True) -> tuple[Row, ...]:
    rows = [
        Row("guided", "QP-guided MPPI (the default)", IDEAL, "kinematic"),
        Row(
            "plain", "plain MPPI (`lq_guide = 0`)", IDEAL, "kinematic", ("--config", "examples/configs/plain-mppi.toml")
        ),
        Row(
            "qp",
            "bounded QP alone (K = 2)",
            IDEAL,
            "kinematic",
            ("--config", "examples/configs/bounded-qp.toml"),
        ),
        Row("cosserat", "QP-guided MPPI", REALISTIC, "kinematic", COSSERAT),
        Row(
            "cosserat-fb",
            "QP-guided MPPI + whole-shape feedback",
            NOISY,
            "kinematic",
            (*COSSERAT, *FEEDBACK),
        ),
    ]
    if model_rows:
        rows += [
            Row("learned", "QP-guided MPPI", REALISTIC, "learned", COSSERAT, True),
            Row(
                "learned-fb",
                "QP-guided MPPI + whole-shape feedback",
                NOISY,
                "learned",
                (*COSSERAT, *FEEDBACK),
                True,
            ),
        ]
    return tuple(rows)


# ------------------------------------------------------------------------------- rendering
def _agg(summary: dict[str, Any], key: str) -> tuple[float, float]:
    a = summary["aggregate"].get(key, {})
    mean, std = a.get("mean"), a.get("std")
    return (math.nan if mean is None else float(mean), math.nan if std is None else float(std))


def _mm(summary: dict[str, Any], key: str, digits: int = 2, spread: bool = True) -> str:
    mean, std = _agg(summary, key)
    if math.isnan(mean):
        return "n/a"
    return f"{mean * 1e3:.{digits}f} ± {std * 1e3:.{digits}f}" if spread else f"{mean * 1e3:.{digits}f}"


def _seconds(summary: dict[str, Any], key: str) -> str:
    """Mean settling time over the trials that settled, and how many did not."""
    vals = [v for v in _trial_values(summary, key) if math.isfinite(v)]
    n = len(summary.get("trials", []))
    if not vals:
        return "never settled"
    text = f"{sum(vals) / len(vals):.2f}"
    return text if len(vals) == n else f"{text} ({n - len(vals)} of {n} never settled)"


def _trial_values(summary: dict[str, Any], key: str) -> list[float]:
    return [float(t["metrics"][key]) for t in summary.get("trials", []) if t["metrics"].get(key) is not None]


def _ran(recipe: Recipe, res: dict[str, dict[str, Any]], name: str) -> Iterator[tuple[Row, dict[str, Any]]]:
    """The recipe's rows that ran (in its order), each with its entry ``name`` (a scenario's summary, or "comparison")."""
    for r in recipe.rows:
        if r.key in res:
            yield r, res[r.key][name]


def _head(cols: Sequence[str]) -> list[str]:
    return ["| " + " | ".join(cols) + " |", "|" + "|".join("---" if i < 3 else "---:" for i in range(len(cols))) + "|"]


def _render_table1(recipe: Recipe, res: dict[str, dict[str, Any]], trials: int) -> list[str]:
    rows = [r for r in recipe.rows if r.key in res]
    lines: list[str] = []
    for metric, title, paper in (
        ("tip_rmse_m", "Tip RMSE (mm), mean ± std over trials", PAPER_RMSE),
        ("tip_mean_m", "Mean tip error (mm)", PAPER_MEAN),
        ("tip_ss_mean_m", "Steady-state mean tip error, t >= 2 s (mm)", None),
    ):
        lines += [f"### {title}", "", *_head(["method", "plant", "model", *TRACKING])]
        for r in rows:
            cells = [_mm(res[r.key][sc], metric) for sc in TRACKING]
            lines.append(f"| {r.method} | {r.plant} | {r.model} | " + " | ".join(cells) + " |")
        if paper is not None:
            cells = [f"{paper[sc]:.1f}" for sc in TRACKING]
            lines.append("| paper (its MPPI) | the paper's simulated robot | its model | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _render_obstacles(recipe: Recipe, res: dict[str, dict[str, Any]], trials: int) -> list[str]:
    lines = [
        *_head(
            [
                "method",
                "plant",
                "model",
                "trials keeping 20 mm",
                "smallest clearance, any trial (mm)",
                "steady-state tip mean (mm)",
                "trials with steady mean <= 1 mm",
            ]
        )
    ]
    for r, s in _ran(recipe, res, "obstacles"):
        clear = _trial_values(s, "min_clearance_m")
        ss = _trial_values(s, "tip_ss_mean_m")
        keep = sum(c >= 0.02 for c in clear)
        good = sum(v <= 1e-3 for v in ss)
        worst = f"{min(clear) * 1e3:.1f}" if clear else "n/a"
        lines.append(
            f"| {r.method} | {r.plant} | {r.model} | {keep} of {len(clear)} | {worst} | "
            f"{_mm(s, 'tip_ss_mean_m')} | {good} of {len(ss)} |"
        )
    lines.append("| paper (its MPPI) | the paper's simulated robot | its model | all | >= 20 (never below) | | |")
    lines += ["", "### Shape-constrained reaching", ""]
    lines += _head(
        ["method", "plant", "model", "final tip error (mm)", "final shape error (mm)", "settling tip / shape (s)"]
    )
    for r, s in _ran(recipe, res, "reaching"):
        settle = " / ".join(_seconds(s, k) for k in ("settling_time_tip_s", "settling_time_shape_s"))
        lines.append(
            f"| {r.method} | {r.plant} | {r.model} | {_mm(s, 'final_tip_error_m')} | "
            f"{_mm(s, 'final_shape_error_m')} | {settle} |"
        )
    lines.append("| paper (its MPPI) | the paper's simulated robot | its model | 8.4 | 5.1 | 1.9 / 2.2 |")
    return [*lines, ""]


def _render_teleop(recipe: Recipe, res: dict[str, dict[str, Any]], trials: int) -> list[str]:
    lines = _head(
        [
            "method",
            "plant",
            "model",
            "final tip error (mm)",
            "final shape error (mm)",
            "command complexity C",
            "eta (1/m)",
            "trials with E below the 0.1 mm resolution",
        ]
    )
    for r, s in _ran(recipe, res, "teleop"):
        c_mean, c_std = _agg(s, "complexity_C")
        e_mean, e_std = _agg(s, "eta")
        floored = sum(v > 0 for v in _trial_values(s, "eta_floored"))
        lines.append(
            f"| {r.method} | {r.plant} | {r.model} | {_mm(s, 'final_tip_error_m', 3)} | "
            f"{_mm(s, 'final_shape_error_m', 3)} | {c_mean:.2f} ± {c_std:.2f} | {e_mean:.0f} ± {e_std:.0f} | "
            f"{floored} of {len(s.get('trials', []))} |"
        )
    lines.append("| paper (its MPPI) | the paper's simulated robot | its model | 9.7 | 6.0 | | | |")
    return [*lines, ""]


def _stat_mm(stat: Any, digits: int = 2) -> str:
    if not isinstance(stat, dict) or stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean'] * 1e3:.{digits}f} ± {stat['std'] * 1e3:.{digits}f}"


def _render_compare(recipe: Recipe, res: dict[str, dict[str, Any]], trials: int) -> list[str]:
    scen = ("circle", "butterfly")
    cols = ["plant", "controller", "model"]
    cols += [f"{s} {m}" for s in scen for m in ("RMSE (mm)", "steady mean (mm)")]
    cols += ["step median (ms)", "model / solve median (ms)", "MPC solver status counts"]
    lines = _head(cols)
    for r, data in _ran(recipe, res, "comparison"):
        for ctrl in data["controllers"]:
            by = {row["scenario"]: row for row in data["rows"] if row["controller"] == ctrl}
            first = by[scen[0]]
            cells = [r.plant, ctrl, str(first.get("model", "kinematic"))]
            for sc in scen:
                cells += [_stat_mm(by[sc]["tip_rmse_m"]), _stat_mm(by[sc]["tip_ss_mean_m"], 3)]
            steps = [by[sc]["step_time_median_s"] * 1e3 for sc in scen]
            cells.append(" / ".join(f"{v:.2f}" for v in steps))
            mt = [by[sc].get("model_time_median_s") for sc in scen]
            st = [by[sc].get("solve_time_median_s") for sc in scen]
            cells.append(
                ", ".join(
                    ("-" if a is None else f"{a * 1e3:.2f}") + " / " + ("-" if b is None else f"{b * 1e3:.2f}")
                    for a, b in zip(mt, st)
                )
            )
            counts: dict[str, int] = {}
            for sc in scen:
                for k, v in by[sc].get("solver_status_counts", {}).items():
                    counts[k] = counts.get(k, 0) + int(v)
            cells.append(", ".join(f"{k}: {v}" for k, v in sorted(counts.items())) or "-")
            lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Times are per control step, circle / butterfly (model: MPPI's backbone and Jacobian update, the MPC's "
        "work outside the solver; solve: the MPC's solver call). Steady mean: t >= 2 s.",
        "",
    ]
    return lines


RECIPES: dict[str, Recipe] = {
    "table1": Recipe(
        title="Table I: tip tracking on the ideal plant and on a robot that is not the model",
        intro=(
            "The paper's five references (parameters randomized as in the paper, 10 s each, tip error "
            "on the *plant* after every command, the approach from the straight robot included). "
            'Rows with plant "nominal = the controller\'s model" are the ideal case (no lag, no noise, '
            "no mismatch): this is why their errors are 10-100x below the paper's. The Cosserat rows are "
            "the realistic ones: the rod's material, tendon coupling and gravity, a first-order actuator "
            "lag of 20 ms and, with shape feedback, 0.5 mm (1 sigma) noise on every measured backbone "
            "point. The QP-guided MPPI centres 75 % of its samples on the minimizer of the linearized "
            "quadratic objective; the plain-MPPI row switches that guide off and the bounded-QP row keeps "
            "only it (see [the controllers](../concepts/controllers.md))."
        ),
        scenarios=("all-tracking",),
        rows=_rows(),
        render=_render_table1,
    ),
    "obstacles": Recipe(
        title="Dynamic obstacles and shape-constrained reaching, ideal and realistic plants",
        intro=(
            "Two spheres oscillating beside a 0.05 m circle (clearance from a densely sampled backbone, "
            "50 points per segment, to the sphere surfaces; the requirement is 20 mm) and the "
            "shape-constrained reaching task (final errors and 2 mm settling times)."
        ),
        scenarios=("obstacles", "reaching"),
        rows=_rows(),
        render=_render_obstacles,
    ),
    "mppi-vs-mpc": Recipe(
        title="QP-guided MPPI against the gradient MPC, on the ideal plant and on a robot that is not the model",
        intro=(
            "Both controllers plan with the same model, horizon (T = 10), first-order (linearized) rollout, "
            "trust region (2 mm per step) and cost weights (`--mpc-model linear`: the gradient MPC solves the "
            "linearized NLP with IPOPT; MPPI samples it): like for like. On the Cosserat rows the robot is "
            "the Cosserat rod with a 20 ms actuator lag; with the learned model MPPI evaluates it through `cwbc.learn.FastHybrid` "
            "and the MPC its CasADi export (the same function, checked to 1e-6 m in the tests). Shape feedback "
            "(0.5 mm sensor noise) applies to MPPI only; its MPC row is the same controller as without."
        ),
        scenarios=("circle,butterfly",),
        rows=(
            Row(
                "ideal",
                "MPPI and MPC",
                IDEAL,
                "kinematic",
                ("--controllers", "mppi,mpc", "--mpc-model", "linear"),
            ),
            Row(
                "cosserat",
                "MPPI and MPC",
                REALISTIC,
                "kinematic",
                ("--controllers", "mppi,mpc", "--mpc-model", "linear", *COSSERAT),
            ),
            Row(
                "cosserat-fb",
                "MPPI and MPC",
                NOISY,
                "kinematic",
                ("--controllers", "mppi", "--mpc-model", "linear", *COSSERAT, *FEEDBACK),
            ),
            Row(
                "learned",
                "MPPI and MPC",
                REALISTIC,
                "learned",
                ("--controllers", "mppi,mpc", "--mpc-model", "linear", *COSSERAT),
                True,
            ),
        ),
        render=_render_compare,
        command="compare",
    ),
    "teleop": Recipe(
        title="Tele-operated shape tracking: errors, command complexity and efficiency",
        intro=(
            "A random operator jogs a virtual robot; the controlled robot tracks its tip and backbone, "
            "seeing only the present shape. Efficiency eta = 1 / (E C), E the mean of the final tip and "
            "shape errors floored at the 0.1 mm shape-sensing resolution: where E is below it (the "
            "ideal plant), eta is 1 / (resolution C) and measures only the operator's command "
            "complexity, so compare E and C there; on the Cosserat rows E is above it and eta "
            "discriminates."
        ),
        scenarios=("teleop",),
        rows=tuple(r for r in _rows() if r.key in ("guided", "cosserat", "cosserat-fb", "learned", "learned-fb")),
        render=_render_teleop,
        page="teleop-efficiency",
    ),
}


# --------------------------------------------------------------------------------- running
def _command(row: Row, scenario: str, trials: int, jobs: int, out: Path, model: str | None) -> list[str]:
    args = ["--scenario", scenario, "--trials", str(trials), "--seed", "0", "--jobs", str(jobs)]
    args += ["--out", str(out), "--no-figures", *row.args]
    if row.needs_model:
        assert model is not None
        args += ["--model", model]
    return args


def _summaries(out: Path, scenario: str, command: str = "simulate") -> dict[str, dict[str, Any]]:
    if command == "compare":
        return {"comparison": json.loads((out / "comparison.json").read_text())}
    if scenario == "all-tracking":
        return {sc: json.loads((out / sc / "summary.json").read_text()) for sc in TRACKING}
    return {scenario: json.loads((out / "summary.json").read_text())}


def _page(
    name: str, recipe: Recipe, res: dict[str, dict[str, Any]], cmds: dict[str, list[str]], trials: int, argv: str
) -> str:
    from cwbc.experiment import provenance

    prov = provenance()
    commit = prov.get("git_commit") or "unknown"
    dirty = prov.get("git_dirty")
    tree = "with uncommitted changes" if dirty else "clean tree" if dirty is not None else "no git"
    m = prov["machine"]
    blas = ", ".join(f"{b.get('internal_api')} {b.get('version')} ({b.get('architecture', '?')})" for b in m["blas"])
    pk = ", ".join(f"{k} {v}" for k, v in prov["packages"].items())
    lines = [
        f"# {recipe.title}",
        "",
        f"<!-- generated by `{argv}`; edit cwbc_cli/reproduce.py, not this file -->",
        "",
        recipe.intro,
        "",
        f"- **Command:** `{argv}` (regenerates this page; {trials} trials per row and task, run seed 0, so "
        "every row sees the same references)",
        f"- **Commit:** `{commit[:10]}` ({tree}); every number on this page comes from this commit and this call",
        f"- **Machine:** {m['cpu']}, {m['cores']} cores; BLAS {blas}",
        f"- **Versions:** Python {prov['python']}, {pk}",
        "",
        *recipe.render(recipe, res, trials),
        "## The command of each row",
        "",
    ]
    rows = {r.key: r for r in recipe.rows}
    for key, argl in cmds.items():
        r = rows[key.split(":")[0]]
        lines.append(f"- {r.method}, {r.plant}, {r.model} model: `cwbc {recipe.command} {shlex.join(argl)}`")
    return "\n".join(lines) + "\n"


@click.command("reproduce")
@click.argument("name", type=click.Choice(sorted(RECIPES)))
@click.option("--trials", type=click.IntRange(min=2), default=10, show_default=True, help="Trials per row and task.")
@click.option("--jobs", type=int, default=1, show_default=True, help="Parallel processes per row (-1: all cores).")
@click.option(
    "--model",
    "model_path",
    type=click.Path(exists=True, file_okay=False),
    default=None,
    help="Learned residual model folder for the learned-model rows (omitted without it).",
)
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), default=None, help="Default results/reproduce/NAME."
)
@click.option(
    "--write-docs", is_flag=True, help="Also write the page to docs/results/NAME.md (teleop: teleop-efficiency.md)."
)
def reproduce_cmd(name, trials, jobs, model_path, out_dir, write_docs):
    """Regenerate a results page: run every row's `cwbc simulate` command from this commit and
    write OUT/NAME.md (the page: tables, the commit, the machine, each row's command) and
    OUT/NAME.json (the summaries).

    \b
    Examples:
      cwbc reproduce table1 --trials 10 --jobs 2 --model results/learn/model --write-docs
      cwbc reproduce obstacles --trials 10 --jobs 2 --write-docs
    """
    from .compare import compare_cmd
    from .simulate import simulate

    recipe = RECIPES[name]
    for need in ("examples/configs", "docs/results") if write_docs else ("examples/configs",):
        if not Path(need).is_dir():
            raise click.UsageError(f"run cwbc reproduce from the root of the cwbc repository: {need}/ not found here")
    out = Path(out_dir) if out_dir is not None else Path("results") / "reproduce" / name
    argv = f"cwbc reproduce {name} --trials {trials} --jobs {jobs}"
    argv += (f" --model {model_path}" if model_path else "") + (" --write-docs" if write_docs else "")
    rows = [r for r in recipe.rows if model_path is not None or not r.needs_model]
    res: dict[str, dict[str, Any]] = {}
    cmds: dict[str, list[str]] = {}
    for r in rows:
        res[r.key] = {}
        for sc in recipe.scenarios:
            row_out = out / r.key / sc
            argl = _command(r, sc, trials, jobs, row_out, model_path)
            click.echo(f"[{r.key}] cwbc {recipe.command} {shlex.join(argl)}", err=True)
            cmd = compare_cmd if recipe.command == "compare" else simulate
            cmd.main([*argl, "--quiet"], prog_name=f"cwbc {recipe.command}", standalone_mode=False)
            res[r.key].update(_summaries(row_out, sc, recipe.command))
            cmds[f"{r.key}:{sc}"] = argl
    page = _page(name, recipe, res, cmds, trials, argv)
    write_text_atomic(out / f"{name}.md", page)
    write_json_atomic(out / f"{name}.json", {"command": argv, "rows": {k: v for k, v in res.items()}})
    if write_docs:
        write_text_atomic(Path("docs") / "results" / f"{recipe.page or name}.md", page)
    click.echo(page)
