"""The comparison study: every controller on identical references and seeds, one table.

:func:`run_comparison` runs, for every scenario and every controller, the same trials (the
scenario draws and the controller seeds come from ``SeedSequence(seed).spawn(n_trials)`` as in
:func:`cwbc.sim.runner.run_trials`, so trial i has the same reference, obstacles and targets for
every controller) and writes

* ``OUT/comparison.md`` -- the table (mean +- std over trials; errors in mm, times in ms or s),
* ``OUT/comparison.csv`` -- the same numbers, one row per (scenario, controller), SI units,
* ``OUT/comparison.json`` -- rows, per-trial metrics, solver status counts, definitions, the
  settings of every controller and the policy's training record,
* ``OUT/error_<scenario>.png`` -- tip (and shape) error over time, mean over trials with the
  min-max band, one line per controller,
* ``OUT/robot.toml``.

Controllers (:data:`CONTROLLERS`): ``mppi`` (whole-body MPPI), ``mpc`` (gradient MPC, IPOPT,
nonlinear model), ``mppi+mpc`` (MPPI seeded by the MPC plan), ``mpc<-mppi`` (MPC started from
the MPPI plan), ``pd`` (Jacobian PD, tip only), ``tip-mppi`` (MPPI, tip terms only), ``policy``
(the learned end-to-end policy; trained into ``OUT/policy`` when no folder is given).

Success of a trial (:func:`trial_success`): tracking -- steady-state mean tip error <=
:data:`SUCCESS_TIP_M`; obstacles -- the same and no step below the clearance threshold;
reaching -- final tip and final shape error both <= :data:`SUCCESS_TIP_M`.
"""

from __future__ import annotations

import collections
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import experiment
from ..control import (
    CONTROLLER_NAMES,
    Controller,
    CostWeights,
    MPCConfig,
    MPPIConfig,
    PDConfig,
    PolicyConfig,
    load_policy,
    make_controller,
    train_policy,
)
from ..control.baselines import tip_only_weights
from ..control.feedback import ShapeCorrectedModel, ShapeFeedback, check_feedback_gain
from ..control.gradient_mpc import SUCCESS_STATUSES
from ..experiment import Backend, ProgressCallback
from ..io import to_jsonable, write_json_atomic, write_text_atomic
from ..plant import Plant
from ..plotting import new_figure, save_png
from ..robot import RobotSpec
from .config import DEFAULT_FEEDBACK_GAIN, SimConfig
from .runner import build_and_run, trial_seeds
from .scenarios import SCENARIOS, Scenario, get_scenario
from .trial import TrialResult

__all__ = [
    "CONTROLLERS",
    "SUCCESS_TIP_M",
    "ComparisonFactory",
    "ComparisonResult",
    "run_comparison",
    "trial_success",
    "parse_list",
]

CONTROLLERS = CONTROLLER_NAMES  # the controllers by name: cwbc.control.registry
#: Error threshold of a successful trial (m).
SUCCESS_TIP_M = 2e-3


def parse_list(text: str | Sequence[str], allowed: Sequence[str], what: str) -> list[str]:
    """``"a,b"`` (or a list) -> ["a", "b"], each checked against ``allowed``; duplicates removed."""
    items = [t.strip() for t in text.split(",")] if isinstance(text, str) else [str(t).strip() for t in text]
    items = [t for t in items if t]
    if not items:
        raise ValueError(f"give at least one {what}; choose from {', '.join(allowed)}")
    bad = [t for t in items if t not in allowed]
    if bad:
        raise ValueError(f"unknown {what}(s) {', '.join(bad)}; choose from {', '.join(allowed)}")
    return list(dict.fromkeys(items))


@dataclass(frozen=True)
class ComparisonFactory:
    """Builds one controller of a named kind per trial (picklable, for parallel trials).

    name : one of :data:`CONTROLLERS`; mppi / mpc / pd : their configs (None = defaults);
    weights : CostWeights shared by the MPPI and MPC variants; policy_dir : folder of a trained
    policy (required for ``policy``); model_path : a trained residual model folder (``cwbc
    train-residual --out DIR``): the MPPI parts plan with the hybrid model (:class:`cwbc.learn.FastHybrid`, loaded once per
    worker process), the gradient-MPC parts with the same model exported to CasADi
    (:func:`cwbc.learn.export.export_symbolic`, naive mode, built once per worker process and
    pps); shape_feedback : the MPPI-based controllers (``mppi``, ``tip-mppi``) plan with their
    model corrected by the measured backbone (:class:`cwbc.control.ShapeFeedback`; the MPC and the
    pairs run without it, and their rows say so); feedback_gain : its filter weight.
    """

    name: str
    mppi: MPPIConfig | None = None
    mpc: MPCConfig | None = None
    pd: PDConfig | None = None
    weights: CostWeights | None = None
    policy_dir: str | os.PathLike[str] | None = None
    model_path: str | None = None
    shape_feedback: bool = False
    feedback_gain: float = DEFAULT_FEEDBACK_GAIN

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {self.name!r}")
        if self.name == "policy" and self.policy_dir is None:
            raise ValueError("the policy controller needs policy_dir (a folder written by `cwbc train-policy`)")
        check_feedback_gain(self.feedback_gain)
        if self.model_path is not None:
            _learned(self.model_path)  # fail early, in the parent, on a bad folder

    @property
    def uses_feedback(self) -> bool:
        return self.shape_feedback and self.name in FEEDBACK_CONTROLLERS

    @property
    def uses_model(self) -> bool:
        return self.model_path is not None and self.name not in ("pd", "policy")

    def _configs(self, seed: int) -> tuple[MPPIConfig, MPCConfig, CostWeights]:
        mppi = (MPPIConfig() if self.mppi is None else self.mppi).replace(seed=int(seed))
        mpc = MPCConfig() if self.mpc is None else self.mpc
        w = CostWeights() if self.weights is None else self.weights
        return mppi, mpc, w

    def __call__(self, spec: RobotSpec, seed: int) -> Controller:
        mppi_cfg, mpc_cfg, w = self._configs(seed)
        model: Any = None
        mpc_model = None
        if self.uses_model:
            assert self.model_path is not None
            model = _learned(self.model_path)
            if self.name in ("mpc", "mppi+mpc", "mpc<-mppi"):
                mpc_model = _learned_casadi(self.model_path, mpc_cfg.points_per_segment, mpc_cfg.model == "linear")
        corrected = None
        if self.uses_feedback:
            corrected = ShapeCorrectedModel(spec, model, gain=self.feedback_gain)
            model = corrected
        ctrl = make_controller(
            self.name,
            spec,
            mppi=mppi_cfg,
            mpc=mpc_cfg,
            pd=self.pd,
            weights=w,
            policy_dir=self.policy_dir,
            model=model,
            mpc_model=mpc_model,
        )
        return ctrl if corrected is None else ShapeFeedback(ctrl, corrected, mppi_cfg.points_per_segment)

    def describe(self) -> dict[str, Any]:
        mppi_cfg, mpc_cfg, w = self._configs(0)
        d: dict[str, Any] = {"controller": self.name}
        if self.name in ("mppi", "mppi+mpc", "mpc<-mppi", "tip-mppi"):
            d["mppi"] = {**to_jsonable(mppi_cfg), "seed": "per trial (SeedSequence child)"}
        if self.name in ("mpc", "mppi+mpc", "mpc<-mppi"):
            d["mpc"] = to_jsonable(mpc_cfg)
            d["solver_options"] = to_jsonable(mpc_cfg.solver_options())
        if self.name == "pd":
            d["pd"] = to_jsonable(PDConfig() if self.pd is None else self.pd)
        if self.name == "policy":
            d["policy_dir"] = str(self.policy_dir)
        if self.name != "pd" and self.name != "policy":
            d["weights"] = to_jsonable(w if self.name != "tip-mppi" else tip_only_weights(w))
        d["model"] = model_label(self)
        d["shape_feedback"] = {"gain": self.feedback_gain} if self.uses_feedback else False
        return d


#: The controllers that take whole-shape feedback in the comparison (the MPPI-based ones).
FEEDBACK_CONTROLLERS = ("mppi", "tip-mppi")


def model_label(factory: ComparisonFactory) -> str:
    """What the controller plans with, for the table: kinematic, learned (torch / CasADi), and
    "+ shape feedback"."""
    linear = factory.mpc is not None and factory.mpc.model == "linear"
    mpc_part = "FastHybrid x0 and J" if linear else "CasADi export"
    if not factory.uses_model:
        base = "kinematic"
    elif factory.name == "mpc":
        base = f"learned ({mpc_part})"
    elif factory.name in ("mppi+mpc", "mpc<-mppi"):
        base = f"learned (FastHybrid; {mpc_part} in the MPC)"
    else:
        base = "learned (FastHybrid)"
    return base + (" + shape feedback" if factory.uses_feedback else "")


def _learned(path: str) -> Any:
    """The trained hybrid model of ``path`` behind its fast evaluator (:class:`cwbc.learn.FastHybrid`:
    the same maths as the torch model, backbone and exact Jacobian in one pass), cached per process."""
    from ..learn import load_fast

    return load_fast(path)


_CASADI_MODELS: dict[tuple[str, int, bool], Any] = {}


def _learned_casadi(path: str, pps: int, linear: bool = False) -> Any:
    """The hybrid model of ``path`` as the CasADi functions the gradient MPC plans with, built
    once per process, sampling and kind: for the linear MPC (x0 and J enter as parameters) the
    compiled evaluator behind two ``casadi.Callback``s (:mod:`cwbc.learn.fast_casadi`, the same
    maths); for the nonlinear MPC, which differentiates the model inside the NLP, the naive CasADi
    export (:func:`cwbc.learn.export.export_symbolic`)."""
    key = (str(Path(path).resolve()), int(pps), bool(linear))
    if key not in _CASADI_MODELS:
        if linear:
            from ..learn.fast_casadi import linearization_functions

            _CASADI_MODELS[key] = linearization_functions(_learned(path), pps)
        else:
            from ..learn import load_cached
            from ..learn.export import export_symbolic

            _CASADI_MODELS[key] = export_symbolic(load_cached(path), pps, mode="naive")
    return _CASADI_MODELS[key]


def trial_success(kind: str, metrics: Mapping[str, float]) -> bool:
    """The success rule of the module docstring for one trial's metrics."""
    if kind == "reaching":
        return bool(
            metrics.get("final_tip_error_m", math.inf) <= SUCCESS_TIP_M
            and metrics.get("final_shape_error_m", math.inf) <= SUCCESS_TIP_M
        )
    ss = metrics.get("tip_ss_mean_m", math.nan)
    ok = math.isfinite(ss) and ss <= SUCCESS_TIP_M
    if kind == "obstacles":
        ok = ok and int(metrics.get("clearance_violations", 1)) == 0
    return bool(ok)


def _one(*args: Any) -> tuple[TrialResult, dict[str, int]]:
    """One trial (:func:`cwbc.sim.runner.build_and_run`), its solver status counts, and only the
    series the comparison's figures need."""
    res, controller = build_and_run(*args)
    counts = dict(getattr(controller, "status_counts", {}) or {})
    keep = ("t", "tip_error", "shape_error", "clearance", "step_time", "model_time", "solve_time")
    res.arrays = {k: res.arrays[k] for k in keep if k in res.arrays}
    return res, counts


@dataclass
class ComparisonResult:
    """Rows of the table (one per scenario and controller, JSON-ready), the per-trial results
    and where they were written."""

    rows: list[dict[str, Any]]
    trials: dict[tuple[str, str], list[TrialResult]]
    summary: dict[str, Any]
    out: Path | None = None
    figures: list[Path] = field(default_factory=list)

    def markdown(self) -> str:
        return comparison_markdown(self.rows, self.summary)


def _stats(vals: Sequence[float]) -> dict[str, Any]:
    a = np.asarray([v for v in vals if v is not None], dtype=float)
    fin = a[np.isfinite(a)]
    return {
        "mean": float(fin.mean()) if fin.size else None,
        "std": float(fin.std()) if fin.size else None,
        "n": int(fin.size),
        "n_nan": int(a.size - fin.size),
    }


def _pooled_median(trials: Sequence[TrialResult], key: str) -> float | None:
    """Median over every step of every trial of a per-step time series (None where absent)."""
    parts = [r.arrays[key] for r in trials if key in r.arrays]
    a = np.concatenate(parts) if parts else np.empty(0)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


def _row(
    scenario: Scenario, name: str, trials: list[TrialResult], counts: list[dict[str, int]], training: str
) -> dict[str, Any]:
    def col(key: str) -> dict[str, Any]:
        return _stats([r.metrics.get(key, math.nan) for r in trials])

    steps = np.concatenate([r.arrays["step_time"] for r in trials])
    status: collections.Counter[str] = collections.Counter()
    for c in counts:
        status.update(c)

    n_fail = sum(v for k, v in status.items() if k not in SUCCESS_STATUSES)
    success = [trial_success(scenario.kind, r.metrics) for r in trials]
    row: dict[str, Any] = {
        "scenario": scenario.name,
        "kind": scenario.kind,
        "controller": name,
        "n_trials": len(trials),
        "tip_rmse_m": col("tip_rmse_m"),
        "tip_mean_m": col("tip_mean_m"),
        "tip_ss_mean_m": col("tip_ss_mean_m"),
        "step_time_median_s": float(np.median(steps)),
        "step_time_p95_s": float(np.percentile(steps, 95)),
        "model_time_median_s": _pooled_median(trials, "model_time"),
        "solve_time_median_s": _pooled_median(trials, "solve_time"),
        "success_rate": float(np.mean(success)),
        "n_success": int(sum(success)),
        "training": training,
        "solver_status_counts": dict(status),
        "solver_failures": int(n_fail),
        "solver_steps": int(sum(status.values())),
    }
    if scenario.kind == "reaching":
        for k in (
            "final_tip_error_m",
            "final_shape_error_m",
            "shape_mean_m",
            "settling_time_tip_s",
            "settling_time_shape_s",
        ):
            row[k] = col(k)
    if scenario.kind == "obstacles":
        row["min_clearance_m"] = col("min_clearance_m")
        row["clearance_violations"] = col("clearance_violations")
    return row


def _fmt(stat: object, scale: float, digits: int, never: str = "n/a") -> str:
    if not isinstance(stat, Mapping) or stat.get("mean") is None:
        return never if isinstance(stat, Mapping) else "-"
    s = f"{stat['mean'] * scale:.{digits}f} ± {stat['std'] * scale:.{digits}f}"
    if stat.get("n_nan"):
        s += f" ({stat['n_nan']} {never})"
    return s


_COLUMNS = [
    ("tip RMSE (mm)", "tip_rmse_m", 1e3, 2, "n/a"),
    ("tip mean (mm)", "tip_mean_m", 1e3, 2, "n/a"),
    ("steady tip mean (mm)", "tip_ss_mean_m", 1e3, 3, "n/a"),
    ("final tip (mm)", "final_tip_error_m", 1e3, 2, "n/a"),
    ("final shape (mm)", "final_shape_error_m", 1e3, 2, "n/a"),
    ("settle tip (s)", "settling_time_tip_s", 1, 2, "never"),
    ("settle shape (s)", "settling_time_shape_s", 1, 2, "never"),
    ("min clearance (mm)", "min_clearance_m", 1e3, 2, "n/a"),
]


def comparison_markdown(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any]) -> str:
    """The comparison table as Markdown (one table per scenario, only its meaningful columns)."""
    lines = [
        "# cwbc compare",
        "",
        f"{summary.get('n_trials')} trial(s) per scenario and controller, seed {summary.get('seed')}, "
        f"plant {summary.get('plant')}; mean ± std over trials.  Success: {summary['definitions']['success']}",
        "",
    ]
    by_scen: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by_scen.setdefault(r["scenario"], []).append(r)
    for scen, rs in by_scen.items():
        cols = [c for c in _COLUMNS if c[1] in rs[0]]
        head = [
            "controller",
            "model",
            *[c[0] for c in cols],
            "success",
            "step median (ms)",
            "step p95 (ms)",
            "model / solve median (ms)",
            "solver failures",
            "training",
        ]
        lines += [
            f"## {scen} ({rs[0]['kind']}, {summary.get('durations_s', {}).get(scen, '?')} s per trial)",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        for r in rs:
            fails = f"{r['solver_failures']}/{r['solver_steps']}" if r["solver_steps"] else "-"
            cells = [
                r["controller"],
                str(r.get("model", "kinematic")),
                *[_fmt(r.get(c[1]), c[2], c[3], c[4]) for c in cols],
                f"{r['n_success']}/{r['n_trials']}",
                f"{r['step_time_median_s'] * 1e3:.2f}",
                f"{r['step_time_p95_s'] * 1e3:.2f}",
                " / ".join(
                    "-" if v is None else f"{v * 1e3:.2f}"
                    for v in (r.get("model_time_median_s"), r.get("solve_time_median_s"))
                ),
                fails,
                r["training"],
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _csv(rows: Sequence[Mapping[str, Any]]) -> str:
    keys = ["scenario", "controller", "n_trials"]
    stat_keys = [
        "tip_rmse_m",
        "tip_mean_m",
        "tip_ss_mean_m",
        "final_tip_error_m",
        "final_shape_error_m",
        "shape_mean_m",
        "settling_time_tip_s",
        "settling_time_shape_s",
        "min_clearance_m",
        "clearance_violations",
    ]
    head = (
        keys
        + [f"{k}_{s}" for k in stat_keys for s in ("mean", "std")]
        + ["success_rate", "step_time_median_s", "step_time_p95_s", "model_time_median_s", "solve_time_median_s"]
        + ["solver_failures", "solver_steps", "training", "plant", "model"]
    )
    out = [",".join(head)]
    for r in rows:
        cells = [str(r[k]) for k in keys]
        for k in stat_keys:
            st = r.get(k)
            for s in ("mean", "std"):
                v = st.get(s) if isinstance(st, Mapping) else None
                cells.append("" if v is None else repr(float(v)))
        cells += [
            repr(r["success_rate"]),
            repr(r["step_time_median_s"]),
            repr(r["step_time_p95_s"]),
            *("" if r.get(k) is None else repr(r[k]) for k in ("model_time_median_s", "solve_time_median_s")),
            str(r["solver_failures"]),
            str(r["solver_steps"]),
            *('"' + str(r.get(k, "")).replace('"', "'") + '"' for k in ("training", "plant", "model")),
        ]
        out.append(",".join(cells))
    return "\n".join(out) + "\n"


def _figure(scenario: str, per_ctrl: Mapping[str, list[TrialResult]], path: Path) -> Path:
    has_shape = any("shape_error" in r.arrays for rs in per_ctrl.values() for r in rs)
    fig = new_figure((11 if has_shape else 6.5, 4))
    axes = fig.subplots(1, 2 if has_shape else 1, squeeze=False)
    for ax, key, title in zip(axes[0], ("tip_error", "shape_error"), ("tip error", "shape error")):
        for i, (name, rs) in enumerate(per_ctrl.items()):
            if key not in rs[0].arrays:
                continue
            t = rs[0].arrays["t"]
            E = np.stack([r.arrays[key] for r in rs]) * 1e3
            color = f"C{i}"
            ax.plot(t, E.mean(axis=0), color=color, label=name, lw=1.4, ls=("-", "--", "-.", ":")[i % 4])
            ax.fill_between(t, E.min(axis=0), E.max(axis=0), color=color, alpha=0.15, lw=0)
        ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{title} (mm)")
        ax.set_title(f"{scenario}: {title} (mean, min-max band)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path, dpi=110, tight=False)


def run_comparison(
    spec: RobotSpec,
    scenarios: Sequence[str] | str = ("butterfly", "reaching", "obstacles"),
    controllers: Sequence[str] | str = CONTROLLERS,
    n_trials: int = 20,
    seed: int = 0,
    jobs: int | Backend = 1,
    out: str | os.PathLike[str] | None = None,
    duration: float | None = None,
    policy_dir: str | os.PathLike[str] | None = None,
    policy_config: PolicyConfig | None = None,
    plant_factory: Callable[[RobotSpec], Plant] | None = None,
    mppi_config: MPPIConfig | None = None,
    mpc_config: MPCConfig | None = None,
    weights: CostWeights | None = None,
    figures: bool = True,
    progress: ProgressCallback | None = None,
    model_path: str | os.PathLike[str] | None = None,
    shape_feedback: bool = False,
    feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
    sensor_noise: float = 0.0,
) -> ComparisonResult:
    """Run every controller on every scenario's identical trials and tabulate.

    scenarios / controllers : names (lists or comma-separated).  duration : seconds per trial
    for every scenario (None: each scenario's default).  policy_dir : a trained policy; when the
    ``policy`` controller is asked for without one, a policy is trained with ``policy_config``
    (default :class:`cwbc.control.baselines.PolicyConfig`) into ``OUT/policy`` (``out`` is then
    required) and its training time is part of the table.  jobs : parallel processes (results do
    not depend on it) or a :class:`cwbc.experiment.Backend`.  progress : ``progress(done, total,
    "scenario / controller")``.  Reachability checks are off (they do not change the controllers' errors).
    model_path, shape_feedback, feedback_gain : what the controllers plan with
    (:class:`ComparisonFactory`); sensor_noise : the shape sensor's noise (m, 1 sigma) seen with
    shape feedback.  Every row names its plant and its model.
    """
    scen_names = parse_list(scenarios, [*tuple(SCENARIOS)], "scenario")
    ctrl_names = parse_list(controllers, CONTROLLERS, "controller")
    seeds = trial_seeds(seed, n_trials)
    backend = experiment.get_backend(jobs)
    if duration is not None and not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds or None, got {duration!r}")
    out_p = None if out is None else Path(out)
    training_note = "none"
    training_record = None
    if "policy" in ctrl_names:
        if policy_dir is None:
            if out_p is None:
                raise ValueError("the policy controller needs policy_dir, or out (it is then trained into OUT/policy)")
            policy_dir = out_p / "policy"
            pol = train_policy(spec, policy_config, out=policy_dir, progress=progress)
        else:
            pol = load_policy(policy_dir, spec)
        tr = pol.training
        if tr is not None:
            training_record = tr.to_dict()
            training_record.pop("history", None)
            training_note = f"{tr.n_states} states, {tr.samples_seen} samples, {tr.train_time_s:.0f} s"
        else:
            training_note = "trained (no record)"
        policy_dir = str(policy_dir)

    config = SimConfig(duration=duration, check_reachability=False, sensor_noise=sensor_noise)
    mpath = None if model_path is None else str(model_path)
    plant_label = "nominal" if plant_factory is None else str(getattr(plant_factory, "__name__", repr(plant_factory)))
    rows: list[dict[str, Any]] = []
    all_trials: dict[tuple[str, str], list[TrialResult]] = {}
    per_trial: list[dict[str, Any]] = []
    descriptions = {}
    durations = {}
    t0 = time.perf_counter()
    for sname in scen_names:
        scenario = get_scenario(sname)
        durations[sname] = float(duration if duration is not None else scenario.default_duration)
        for cname in ctrl_names:
            factory = ComparisonFactory(
                cname,
                mppi_config,
                mpc_config,
                None,
                weights,
                policy_dir if cname == "policy" else None,
                model_path=mpath,
                shape_feedback=shape_feedback,
                feedback_gain=feedback_gain,
            )
            descriptions[cname] = factory.describe()
            tasks = [(spec, scenario, factory, plant_factory, config, i, s, c) for i, (s, c) in enumerate(seeds)]
            results = experiment.run_map(_one, tasks, backend, progress, label=f"compare {sname} / {cname}")
            trials = [r for r, _ in results]
            counts = [c for _, c in results]
            all_trials[(sname, cname)] = trials
            row = _row(scenario, cname, trials, counts, training_note if cname == "policy" else "none")
            row["plant"] = plant_label
            row["model"] = model_label(factory)
            rows.append(row)
            for r, c in results:
                per_trial.append(
                    {
                        "scenario": sname,
                        "controller": cname,
                        "trial": r.index,
                        "params": r.params,
                        "metrics": r.metrics,
                        "success": trial_success(scenario.kind, r.metrics),
                        "solver_status_counts": c,
                    }
                )
    summary: dict[str, Any] = {
        "n_trials": int(n_trials),
        "seed": int(seed),
        "scenarios": scen_names,
        "controllers": ctrl_names,
        "durations_s": durations,
        "plant": plant_label,
        "model": "kinematic" if mpath is None else f"learned residual: {mpath}",
        "shape_feedback": {"controllers": list(FEEDBACK_CONTROLLERS), "gain": feedback_gain}
        if shape_feedback
        else False,
        "sensor_noise_m": sensor_noise,
        "wall_time_s": time.perf_counter() - t0,
        "backend": backend.describe(),
        "units": "SI: metres and seconds (keys end in _m or _s); the Markdown table prints mm and ms",
        "definitions": {
            "success": (
                f"tracking: steady-state mean tip error <= {SUCCESS_TIP_M * 1e3:g} mm; obstacles: the same and no step "
                f"with clearance < {config.clearance_threshold} m; reaching: final tip and final shape error both <= "
                f"{SUCCESS_TIP_M * 1e3:g} mm"
            ),
            "tip error": "plant tip after each command vs the reference at that time, initial approach included",
            "steady": f"samples with t >= {config.settle_window} s",
            "settling time": f"earliest time after which the error stays <= {config.settle_threshold} m (never: not settled)",
            "step time": "wall time of controller.step, pooled over all steps of all trials (median, 95th percentile)",
            "solver failures": "MPC solves whose status is not one of " + ", ".join(SUCCESS_STATUSES),
            "identical trials": "trial i of a scenario has the same reference, obstacles, target and seed for every controller",
        },
        "controllers_config": descriptions,
        "policy_training": training_record,
        "robot": spec.to_dict(),
        "provenance": experiment.provenance(backend=backend),
    }
    result = ComparisonResult(rows=rows, trials=all_trials, summary=summary)
    if out_p is not None:
        out_p.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out_p / "comparison.md", result.markdown())
        write_text_atomic(out_p / "comparison.csv", _csv(rows))
        payload = {**summary, "rows": rows, "trials": per_trial}
        write_json_atomic(out_p / "comparison.json", payload)
        write_json_atomic(out_p / "provenance.json", summary["provenance"])
        spec.to_toml(out_p / "robot.toml")
        result.out = out_p
        if figures:
            for sname in scen_names:
                per = {c: all_trials[(sname, c)] for c in ctrl_names}
                result.figures.append(_figure(sname, per, out_p / f"error_{sname}.png"))
    return result
