"""Batches of closed-loop trials and their result files (``cwbc simulate``).

Seeds: ``SeedSequence(seed).spawn(n_trials)`` gives one child per trial (:func:`cwbc.experiment.trial_seeds`);
each child spawns two more, one for the scenario's random draws and one for the controller's seed.
A trial's result depends only on its child, so it does not depend on ``jobs``.  Trials run
through :func:`cwbc.experiment.run_map`.

Files (all written atomically, see :mod:`cwbc.io`): ``DIR/summary.json``, ``DIR/trials.csv``,
``DIR/robot.toml``, ``DIR/config.toml`` (MPPI runs), ``DIR/provenance.json``, ``DIR/trial_XXX.npz``
and the figures of :mod:`cwbc.sim.plots`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import experiment
from .. import metrics as M
from ..control import Controller
from ..experiment import Backend, ProgressCallback, provenance
from ..io import save_npz_atomic, write_json_atomic, write_text_atomic
from ..plant import NominalPlant, Plant
from ..robot import RobotSpec
from .config import MPPIFactory, SimConfig, config_toml
from .scenarios import Scenario, resolve_scenarios
from .trial import TrialResult, run_trial

__all__ = [
    "ScenarioResult",
    "run_trials",
    "run_scenario",
    "simulate",
    "trial_seeds",
    "build_and_run",
]


def _nominal_plant_factory(spec: RobotSpec) -> NominalPlant:
    return NominalPlant(spec)


@dataclass
class ScenarioResult:
    """All trials of one scenario, the aggregate and the folder they were written to."""

    scenario: str
    kind: str
    trials: list[TrialResult]
    aggregate: dict[str, dict[str, float]]
    summary: dict[str, Any]
    out: Path | None = None
    figures: list[Path] = field(default_factory=list)


def trial_seeds(seed: int, n_trials: int) -> list[tuple[np.random.SeedSequence, int]]:
    """Per trial: (the scenario's SeedSequence, the controller's integer seed), both from the
    trial's child of :func:`cwbc.experiment.trial_seeds`."""
    out = []
    for child in experiment.trial_seeds(seed, n_trials):
        scen, ctrl = child.spawn(2)
        out.append((scen, int(ctrl.generate_state(1, dtype=np.uint32)[0])))
    return out


def sensor_rng(ctrl_seed: int) -> np.random.Generator:
    """The shape sensor's noise stream of the trial whose controller seed is ``ctrl_seed``
    (its own stream: the noise does not shift the controller's or the scenario's draws)."""
    return np.random.default_rng(np.random.SeedSequence(int(ctrl_seed), spawn_key=(_SENSOR_STREAM,)))


_SENSOR_STREAM = 0x5E5


def build_and_run(
    spec: RobotSpec,
    scenario: Scenario,
    controller_factory: Callable[[RobotSpec, int], Controller],
    plant_factory: Callable[[RobotSpec], Plant] | None,
    config: SimConfig,
    index: int,
    scen_ss: np.random.SeedSequence,
    ctrl_seed: int,
) -> tuple[TrialResult, Controller]:
    """Trial ``index``: draw the scenario from ``scen_ss``, build a fresh controller (seed
    ``ctrl_seed``) and plant (default :class:`NominalPlant`), run it; returns the result and the
    controller (for its own statistics)."""
    rng = np.random.default_rng(scen_ss)
    setup = scenario.trial(spec, rng, config.duration)
    controller = controller_factory(spec, ctrl_seed)
    plant = (plant_factory or _nominal_plant_factory)(spec)
    res = run_trial(spec, setup, controller, plant, config, index=index, sensor_rng=sensor_rng(ctrl_seed))
    res.params["controller_seed"] = ctrl_seed
    return res, controller


def _one_trial(*args: Any) -> TrialResult:
    return build_and_run(*args)[0]


def run_trials(
    spec: RobotSpec,
    scenario: Scenario,
    controller_factory: Callable[[RobotSpec, int], Controller],
    n_trials: int,
    seed: int = 0,
    jobs: int | Backend = 1,
    config: SimConfig = SimConfig(),
    plant_factory: Callable[[RobotSpec], Plant] | None = None,
    progress: ProgressCallback | None = None,
) -> list[TrialResult]:
    """Run ``n_trials`` trials of ``scenario`` through :func:`cwbc.experiment.run_map`.

    controller_factory(spec, seed) -> a fresh controller per trial; plant_factory(spec) -> a
    fresh plant (default :class:`NominalPlant`); jobs : worker processes (-1: every core) or a
    :class:`cwbc.experiment.Backend`; progress : ``progress(done, total, scenario name)``.
    Results are ordered by trial index and do not depend on ``jobs``.
    """
    if not isinstance(jobs, Backend):
        experiment.check_jobs(jobs)
    seeds = trial_seeds(seed, n_trials)
    tasks = [(spec, scenario, controller_factory, plant_factory, config, i, s, c) for i, (s, c) in enumerate(seeds)]
    return experiment.run_map(_one_trial, tasks, jobs, progress or None, label=scenario.name)


# --------------------------------------------------------------------------------- outputs
def _controller_description(controller_factory: object) -> Any:
    describe = getattr(controller_factory, "describe", None)
    if callable(describe):
        return describe()
    return {"controller": getattr(controller_factory, "__name__", type(controller_factory).__name__)}


def _metrics_csv(trials: Sequence[TrialResult]) -> str:
    """Per-trial metrics as CSV text (one row per trial, SI units as the column names say)."""
    keys: list[str] = []
    for r in trials:
        keys += [k for k in r.metrics if k not in keys]
    lines = [",".join(["trial", *keys])]
    for r in trials:
        cells = [str(r.index)]
        for k in keys:
            v = r.metrics.get(k)
            cells.append("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else repr(float(v)))
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def run_scenario(
    spec: RobotSpec,
    scenario: Scenario,
    controller_factory: Callable[[RobotSpec, int], Controller],
    n_trials: int,
    seed: int = 0,
    jobs: int | Backend = 1,
    config: SimConfig = SimConfig(),
    out: str | os.PathLike[str] | None = None,
    plant_factory: Callable[[RobotSpec], Plant] | None = None,
    figures: bool = True,
    progress: ProgressCallback | None = None,
    gif: bool = True,
) -> ScenarioResult:
    """Run one scenario's trials and, with ``out``, write ``summary.json``, ``trials.csv``
    (per-trial metrics), ``robot.toml``, ``config.toml`` (MPPI runs: loads back with
    :func:`cwbc.sim.config.load_config_file`), ``provenance.json`` (what made the result, also
    under ``summary["provenance"]``), ``trial_XXX.npz`` and figures into that folder.  Interrupted
    (:class:`cwbc.experiment.PartialResults`), it writes the finished trials without figures,
    ``summary["interrupted"]`` says how many, and re-raises."""
    interrupted: experiment.PartialResults | None = None
    try:
        trials = run_trials(spec, scenario, controller_factory, n_trials, seed, jobs, config, plant_factory, progress)
    except experiment.PartialResults as exc:  # Ctrl-C: write the finished trials, then stop
        if out is None or not exc.results:
            raise
        interrupted, trials, figures = exc, exc.finished(), False
    agg = M.aggregate([r.metrics for r in trials])
    n_bad = sum(int(r.metrics.get("unreachable_points", 0)) for r in trials)
    dt = float(trials[0].arrays["dt"])
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "kind": scenario.kind,
        "description": scenario.description,
        "n_trials": int(n_trials),
        "seed": int(seed),
        "config": {
            "sim": {**config.to_dict(), "dt_used": dt},
            "controller": _controller_description(controller_factory),
            "plant": "nominal" if plant_factory is None else getattr(plant_factory, "__name__", repr(plant_factory)),
        },
        "robot": spec.to_dict(),
        "units": "SI: metres and seconds (keys end in _m or _s)",
        "definitions": {
            "tip error": "distance between the plant's tip after each command and the reference at that time",
            "tip_rmse_m / tip_mean_m / tip_max_m": "over the whole run, initial approach from the straight robot included",
            "tip_ss_mean_m / tip_ss_max_m": f"over samples with t >= {config.settle_window} s",
            "settling_time_*_s": f"earliest time after which the error stays <= {config.settle_threshold} m (null: never)",
            "shape error": "mean over backbone points of the distance to the reference backbone",
            "min_clearance_m": (
                f"smallest distance from the backbone ({config.clearance_points_per_segment} points per segment) "
                "to the sphere surfaces over the run"
            ),
            "clearance_violations": f"steps with clearance < {config.clearance_threshold} m",
            "unreachable_points": "reference samples no bounded IK solution reaches within 0.2 mm",
            "tip_*_reachable_m": "present when some samples are unreachable: the same error over the reachable ones",
        },
        "reachability": {
            "total_unreachable_points": n_bad,
            "trials_with_unreachable_points": sum(1 for r in trials if r.metrics.get("unreachable_points", 0) > 0),
        },
        "trials": [
            {
                "trial": r.index,
                "file": f"trial_{r.index:03d}.npz",
                "reference": r.reference,
                "params": r.params,
                "metrics": r.metrics,
                "reachability": r.reachability,
            }
            for r in trials
        ],
        "aggregate": agg,
        "provenance": provenance(backend=experiment.get_backend(jobs)),
    }
    if interrupted is not None:
        summary["interrupted"] = {"trials_finished": len(trials), "trials_requested": int(n_trials)}
    extra_figures = []
    if scenario.report is not None:  # scenario keys and figures (teleop)
        extra_figures = list(
            scenario.report(trials, summary, Path(out) if (out is not None and figures) else None) or []
        )
    result = ScenarioResult(scenario.name, scenario.kind, trials, agg, summary)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for r in trials:
            save_npz_atomic(out / f"trial_{r.index:03d}.npz", **r.arrays)
        spec.to_toml(out / "robot.toml")
        write_json_atomic(out / "summary.json", summary)
        write_json_atomic(out / "provenance.json", summary["provenance"])
        write_text_atomic(out / "trials.csv", _metrics_csv(trials))
        cfg_text = config_toml(controller_factory, config, dt)
        if cfg_text is not None:
            write_text_atomic(out / "config.toml", cfg_text)
        result.out = out
        if figures:
            from .plots import scenario_figures

            result.figures = scenario_figures(trials, spec, out, gif=gif, settle_threshold=config.settle_threshold)
            result.figures += extra_figures
    if interrupted is not None:
        raise interrupted
    return result


def simulate(
    spec: RobotSpec,
    scenario: str | Scenario,
    controller_factory: Callable[[RobotSpec, int], Controller] | None = None,
    n_trials: int = 1,
    seed: int = 0,
    jobs: int | Backend = 1,
    config: SimConfig = SimConfig(),
    out: str | os.PathLike[str] | None = None,
    plant_factory: Callable[[RobotSpec], Plant] | None = None,
    figures: bool = True,
    progress: ProgressCallback | None = None,
    gif: bool = True,
) -> list[ScenarioResult]:
    """Run a scenario by name (or a :class:`Scenario`), e.g. ``"circle"`` or ``"all-tracking"``.

    controller_factory defaults to :class:`MPPIFactory` (the paper's MPPI with default
    settings).  With several scenarios ("all-tracking") each goes to ``out/<name>/`` and
    ``out/summary.json`` gathers their aggregates.  Returns one :class:`ScenarioResult` each.
    """
    if controller_factory is None:
        controller_factory = MPPIFactory()
    scenarios: Sequence[Scenario] = [scenario] if isinstance(scenario, Scenario) else resolve_scenarios(scenario)
    multi = len(scenarios) > 1
    results = []
    for sc in scenarios:
        sub = None if out is None else (Path(out) / sc.name if multi else Path(out))
        results.append(
            run_scenario(
                spec, sc, controller_factory, n_trials, seed, jobs, config, sub, plant_factory, figures, progress, gif
            )
        )
    if multi and out is not None:
        out = Path(out)
        spec.to_toml(out / "robot.toml")
        write_json_atomic(
            out / "summary.json",
            {
                "scenario": scenario if isinstance(scenario, str) else scenario.name,
                "n_trials": int(n_trials),
                "seed": int(seed),
                "config": results[0].summary["config"],
                "robot": spec.to_dict(),
                "provenance": results[0].summary["provenance"],
                "scenarios": {r.scenario: {"folder": r.scenario, "aggregate": r.aggregate} for r in results},
            },
        )
    return results
