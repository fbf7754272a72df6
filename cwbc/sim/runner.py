"""Closed-loop simulation: any plant, any controller with ``step``, honest metrics, result files.

One control step ``k = 0..N-1`` at time ``t_k = k dt``:

1. the controller gets the plant's actual actuation ``q_k``, the tip reference over its
   horizon ``p_ref(t_{k+1}) .. p_ref(t_{k+T})`` (T, 3), the shape reference where the
   scenario has one, and the obstacles over the horizon (their motion is known to it);
2. its command is checked (finite, inside the limits -- never clipped silently) and applied
   to the plant for ``dt``;
3. the plant's own backbone is read back and recorded at ``t_{k+1}``; the tip error is the
   distance between the *plant's* tip and ``p_ref(t_{k+1})``.

So the recorded series have ``N = round(duration / dt)`` samples at ``t = dt, 2 dt, .. N dt``.

Seeds: ``SeedSequence(seed).spawn(n_trials)`` gives one child per trial; each child spawns
two more, one for the scenario's random draws and one for the controller's seed.  A trial's
result depends only on its child, so it does not depend on ``jobs``.

Files (all written atomically, see :mod:`cwbc.io`): ``DIR/summary.json``, ``DIR/trials.csv``,
``DIR/robot.toml``, ``DIR/config.toml`` (MPPI runs), ``DIR/trial_XXX.npz`` and the figures of :mod:`cwbc.sim.plots`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from ..io import save_npz_atomic, write_text_atomic
from ..model import backbone as model_backbone
from ..plant import NominalPlant
from ..robot import RobotSpec
from . import metrics as M
from .obstacles import CLEARANCE_THRESHOLD, sphere_clearance
from .references import check_reachability
from .scenarios import Scenario, TrialSetup, resolve_scenarios

__all__ = [
    "Plant",
    "Controller",
    "NominalPlant",
    "SimConfig",
    "MPPIFactory",
    "TrialResult",
    "ScenarioResult",
    "run_trial",
    "run_trials",
    "run_scenario",
    "simulate",
    "trial_seeds",
    "load_config_file",
    "config_toml",
]


# ------------------------------------------------------------------------------ protocols
@runtime_checkable
class Plant(Protocol):
    """The simulated "real robot".

    ``reset(q0 (nq,))``; ``apply(q_cmd (nq,), dt) -> q_actual (nq,)`` advances it by ``dt``
    seconds under the command; ``backbone(points_per_segment=None) -> (m, 3)`` its current
    backbone (``m = n_segments * points_per_segment``, the plant's own default when None).
    """

    def reset(self, q0: np.ndarray) -> None: ...

    def apply(self, q_cmd: np.ndarray, dt: float) -> np.ndarray: ...

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray: ...


@runtime_checkable
class Controller(Protocol):
    """Anything with ``step(q (nq,), tip_ref (T, 3), shape_ref=None, obstacles=None) -> (nq,)``."""

    def step(self, q: np.ndarray, tip_ref: np.ndarray, shape_ref: Any = None, obstacles: Any = None) -> np.ndarray: ...


def _nominal_plant_factory(spec: RobotSpec) -> NominalPlant:
    return NominalPlant(spec)


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SimConfig:
    """Simulation settings (SI units).

    dt : control period (s); None -> the controller's ``config.dt`` when it has one, else 0.05.
    horizon : reference horizon T handed to the controller when it has no ``config.horizon``.
    duration : run length (s); None -> the scenario's default.
    settle_window : steady-state metrics use samples with ``t >= settle_window`` (s).
    settle_threshold : settling-time threshold for tip and shape error (m).
    points_per_segment : backbone sampling recorded and used for shape errors.
    clearance_points_per_segment : dense sampling for the obstacle clearance.
    clearance_threshold : required clearance (m), reported as violations.
    check_reachability : solve an IK for every reference sample and report misses.
    """

    dt: float | None = None
    horizon: int = 10
    duration: float | None = None
    settle_window: float = M.DEFAULT_SETTLE_WINDOW
    settle_threshold: float = M.DEFAULT_SETTLE_THRESHOLD
    points_per_segment: int = 10
    clearance_points_per_segment: int = 50
    clearance_threshold: float = CLEARANCE_THRESHOLD
    check_reachability: bool = True

    def __post_init__(self) -> None:
        def pos(name: str, allow_none: bool = False) -> None:
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"SimConfig.{name} must be a positive number, got {v!r}")
            object.__setattr__(self, name, float(v))

        pos("dt", True)
        pos("duration", True)
        pos("settle_threshold")
        pos("clearance_threshold")
        sw = self.settle_window
        if isinstance(sw, bool) or not isinstance(sw, (int, float)) or not math.isfinite(sw) or sw < 0:
            raise ValueError(f"SimConfig.settle_window must be >= 0 seconds, got {sw!r}")
        object.__setattr__(self, "settle_window", float(sw))
        for name in ("horizon", "points_per_segment", "clearance_points_per_segment"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"SimConfig.{name} must be an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not isinstance(self.check_reachability, bool):
            raise ValueError(f"SimConfig.check_reachability must be true or false, got {self.check_reachability!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class MPPIFactory:
    """Builds one ``cwbc.control.MPPI`` per trial with the trial's seed (imported lazily).

    config : MPPIConfig or None (defaults); weights : CostWeights or None (defaults);
    model_path : None (the kinematic model) or a trained residual model folder
    (``cwbc train-residual --out DIR``), loaded once per worker process and given to MPPI as
    its model.
    """

    def __init__(self, config: Any = None, weights: Any = None, model_path: str | os.PathLike[str] | None = None) -> None:
        from cwbc.control import CostWeights, MPPIConfig  # noqa: PLC0415

        self.config = MPPIConfig() if config is None else config
        self.weights = CostWeights() if weights is None else weights
        self.model_path = None if model_path is None else str(model_path)
        if self.model_path is not None:
            _load_model(self.model_path)  # fail early, in the parent, on a bad path

    @property
    def dt(self) -> float:
        return float(self.config.dt)

    def __call__(self, spec: RobotSpec, seed: int) -> Any:
        from cwbc.control import MPPI  # noqa: PLC0415

        cfg = dataclasses.replace(self.config, seed=int(seed)) if _has_field(self.config, "seed") else self.config
        model = None if self.model_path is None else _load_model(self.model_path)
        return MPPI(spec, config=cfg, weights=self.weights, model=model)

    def describe(self) -> dict[str, Any]:
        mppi = _jsonable(self.config)
        if isinstance(mppi, dict) and "seed" in mppi:
            mppi["seed"] = "per trial: trials[i].params.controller_seed (from SeedSequence(seed).spawn)"
        model = "kinematic" if self.model_path is None else f"learned residual: {self.model_path}"
        return {"controller": "mppi", "model": model, "mppi": mppi, "weights": _jsonable(self.weights)}


_MODELS: dict[str, Any] = {}


def _load_model(path: str) -> Any:
    """A trained hybrid model, cached per process (torch imported only when used)."""
    if path not in _MODELS:
        from cwbc.learn import HybridModel  # noqa: PLC0415

        _MODELS[path] = HybridModel.load(path)
    return _MODELS[path]


def _has_field(obj: Any, name: str) -> bool:
    return dataclasses.is_dataclass(obj) and any(f.name == name for f in dataclasses.fields(obj))


def _jsonable(obj: Any) -> Any:
    """Dataclasses, numpy arrays and scalars -> JSON-ready Python; NaN/inf -> None."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not f.name.startswith("_")}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if obj is None or isinstance(obj, str):
        return obj
    return repr(obj)


# ---------------------------------------------------------------------------------- results
@dataclass
class TrialResult:
    """One trial: ``metrics`` (flat, SI, JSON-ready), ``arrays`` (what goes into the npz), the
    scenario parameters and the reachability report."""

    index: int
    scenario: str
    kind: str
    metrics: dict[str, float]
    arrays: dict[str, np.ndarray]
    params: dict[str, Any]
    reachability: dict[str, Any] | None = None
    reference: dict[str, Any] = field(default_factory=dict)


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
    """Per trial: (the scenario's SeedSequence, the controller's integer seed)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    out = []
    for child in np.random.SeedSequence(int(seed)).spawn(n_trials):
        scen, ctrl = child.spawn(2)
        out.append((scen, int(ctrl.generate_state(1, dtype=np.uint32)[0])))
    return out


# ------------------------------------------------------------------------------- one trial
def _controller_attr(controller: Any, name: str) -> Any:
    cfg = getattr(controller, "config", None)
    return getattr(cfg, name, None) if cfg is not None else None


def _controller_pps(controller: Any) -> int | None:
    for name in ("points_per_segment", "pps"):
        v = _controller_attr(controller, name)
        if v is not None:
            return int(v)
    return None


def run_trial(
    spec: RobotSpec,
    setup: TrialSetup,
    controller: Any,
    plant: Any = None,
    config: SimConfig = SimConfig(),
    index: int = 0,
) -> TrialResult:
    """Run one closed-loop trial and compute its metrics.

    Returns a :class:`TrialResult` whose ``arrays`` hold ``t (N,)``, ``q (N, nq)`` (plant),
    ``q_cmd (N, nq)``, ``tip (N, 3)``, ``tip_ref (N, 3)``, ``tip_error (N,)``,
    ``backbone (N, m, 3)``, ``step_time (N,)`` and, where present, ``shape_ref (m, 3)``,
    ``shape_error (N,)``, ``obstacles (N, k, 3)``, ``obstacle_radius (k,)``, ``clearance (N,)``.
    """
    if not hasattr(controller, "step"):
        raise ValueError(f"controller must have a step(q, tip_ref, shape_ref=None, obstacles=None) method, got {controller!r}")
    plant = NominalPlant(spec, config.points_per_segment) if plant is None else plant
    ctrl_dt = _controller_attr(controller, "dt")
    dt = config.dt if config.dt is not None else (float(ctrl_dt) if ctrl_dt is not None else 0.05)
    if ctrl_dt is not None and abs(float(ctrl_dt) - dt) > 1e-12:
        raise ValueError(
            f"control period mismatch: the simulation runs at dt = {dt} s but the controller's config.dt = "
            f"{ctrl_dt} s; set them equal (e.g. dt in the [mppi] table of the config file)"
        )
    horizon = _controller_attr(controller, "horizon")
    T = int(horizon) if horizon is not None else config.horizon
    duration = setup.duration
    n = int(round(duration / dt))
    if n < 1:
        raise ValueError(f"duration {duration} s is shorter than one control period dt = {dt} s")
    t_all = dt * np.arange(n + T + 1)
    ref_all = setup.reference.positions(t_all)  # (n+T+1, 3)
    pps = config.points_per_segment
    ctrl_pps = _controller_pps(controller) or pps
    shape_ref_ctrl = setup.shape_ref(spec, ctrl_pps)
    shape_ref_rec = setup.shape_ref(spec, pps)
    shape_seq = getattr(setup, "shape_reference", None)  # time-varying shape reference (teleop)
    preview = bool(getattr(setup, "preview", True))
    if shape_seq is not None:
        shape_all_ctrl = np.asarray(shape_seq.backbones(spec, t_all, ctrl_pps), dtype=float)
        shape_ref_rec = np.asarray(shape_seq.backbones(spec, t_all[1 : n + 1], pps), dtype=float)
    obs = setup.obstacles
    if obs is not None:
        centers_all = obs.centers(t_all)  # (n+T+1, k, 3)
        radius = obs.radius
        from .obstacles import to_controller_obstacles

        try:
            to_controller_obstacles(centers_all[1 : 1 + T], radius)
            convert: Callable[[np.ndarray], Any] = lambda c: to_controller_obstacles(c, radius)  # noqa: E731
        except ImportError:  # controller package absent: plain arrays
            convert = lambda c: {"centers": c, "radius": radius}  # noqa: E731

    nq = spec.nq
    q_rec = np.empty((n, nq))
    qc_rec = np.empty((n, nq))
    tip_rec = np.empty((n, 3))
    bb_rec = np.empty((n, spec.n_segments * pps, 3))
    step_time = np.empty(n)
    clearance = np.empty(n) if obs is not None else None

    if hasattr(controller, "reset"):
        controller.reset()
    plant.reset(np.asarray(setup.q0, dtype=float))
    bb0 = np.asarray(plant.backbone(pps), dtype=float)
    q = np.asarray(setup.q0, dtype=float).copy()
    for k in range(n):
        # preview=False: only the present reference (t_k), held over the horizon
        tip_ref = ref_all[k + 1 : k + 1 + T] if preview else ref_all[k]
        if shape_seq is not None:
            shape_ref_ctrl = shape_all_ctrl[k + 1 : k + 1 + T] if preview else shape_all_ctrl[k]
        obstacles = convert(centers_all[k + 1 : k + 1 + T]) if obs is not None else None
        t0 = time.perf_counter()
        q_cmd = controller.step(q, tip_ref, shape_ref=shape_ref_ctrl, obstacles=obstacles)
        step_time[k] = time.perf_counter() - t0
        q_cmd = np.asarray(q_cmd, dtype=float)
        if q_cmd.shape != (nq,) or not np.all(np.isfinite(q_cmd)):
            raise ValueError(
                f"step {k} (t = {k * dt:.3f} s): the controller returned {q_cmd!r}; expected {nq} finite numbers"
            )
        try:
            spec.check(q_cmd, name=f"q_cmd at step {k}", tol=1e-12)
        except ValueError as exc:
            raise ValueError(f"controller command outside the actuation limits: {exc}") from None
        q = np.asarray(plant.apply(q_cmd, dt), dtype=float).copy()
        q_rec[k] = q
        qc_rec[k] = q_cmd
        bb = np.asarray(plant.backbone(pps), dtype=float)
        bb_rec[k] = bb
        tip_rec[k] = bb[-1]
        if obs is not None:
            dense = np.asarray(plant.backbone(config.clearance_points_per_segment), dtype=float)
            clearance[k] = sphere_clearance(dense, centers_all[k + 1], radius)

    t = t_all[1 : n + 1]
    tip_ref_rec = ref_all[1 : n + 1]
    err = M.tip_errors(tip_rec, tip_ref_rec)
    tm = M.tracking_metrics(t, err, config.settle_window)
    metrics: dict[str, float] = {f"tip_{k}_m": v for k, v in tm.items()}
    tt = M.timing_metrics(step_time)
    metrics["step_time_median_s"] = tt["median"]
    metrics["step_time_p95_s"] = tt["p95"]
    arrays: dict[str, np.ndarray] = {
        "t": t,
        "q": q_rec,
        "q_cmd": qc_rec,
        "tip": tip_rec,
        "tip_ref": tip_ref_rec,
        "tip_error": err,
        "backbone": bb_rec,
        "backbone0": bb0,
        "q0": np.asarray(setup.q0, dtype=float),
        "step_time": step_time,
        "dt": np.array(dt),
    }
    if shape_ref_rec is not None:
        se = M.shape_errors(bb_rec, shape_ref_rec)
        arrays["shape_ref"] = shape_ref_rec
        arrays["shape_error"] = se
        metrics["final_tip_error_m"] = float(err[-1])
        metrics["final_shape_error_m"] = float(se[-1])
        metrics["shape_mean_m"] = float(se.mean())
        metrics["settling_time_tip_s"] = M.settling_time(t, err, config.settle_threshold)
        metrics["settling_time_shape_s"] = M.settling_time(t, se, config.settle_threshold)
    if obs is not None:
        arrays["obstacles"] = centers_all[1 : n + 1]
        arrays["obstacle_radius"] = radius
        arrays["clearance"] = clearance
        metrics["min_clearance_m"] = float(clearance.min())
        metrics["clearance_violations"] = int(np.sum(clearance < config.clearance_threshold))
    hook = getattr(setup, "metrics_hook", None)
    if hook is not None:
        metrics.update(hook(arrays, metrics))
    reach = None
    if config.check_reachability:
        rep = check_reachability(spec, tip_ref_rec)
        reach = rep.to_dict(t)
        arrays["reference_unreachable"] = rep.residual > rep.tol
        metrics["unreachable_points"] = rep.n_unreachable
        if 0 < rep.n_unreachable < err.size:  # the same errors over the reachable samples only
            ok = rep.residual <= rep.tol
            metrics["tip_rmse_reachable_m"] = float(np.sqrt(np.mean(err[ok] ** 2)))
            metrics["tip_mean_reachable_m"] = float(err[ok].mean())
    return TrialResult(
        index=index,
        scenario=setup.scenario,
        kind=setup.kind,
        metrics=metrics,
        arrays=arrays,
        params=_jsonable(dict(setup.params)),
        reachability=reach,
        reference=_jsonable(setup.reference.describe()),
    )


def _one_trial(
    spec: RobotSpec,
    scenario: Scenario,
    controller_factory: Callable[[RobotSpec, int], Any],
    plant_factory: Callable[[RobotSpec], Any] | None,
    config: SimConfig,
    index: int,
    scen_ss: np.random.SeedSequence,
    ctrl_seed: int,
) -> TrialResult:
    rng = np.random.default_rng(scen_ss)
    setup = scenario.trial(spec, rng, config.duration)
    controller = controller_factory(spec, ctrl_seed)
    plant = (plant_factory or _nominal_plant_factory)(spec)
    res = run_trial(spec, setup, controller, plant, config, index=index)
    res.params["controller_seed"] = ctrl_seed
    return res


def run_trials(
    spec: RobotSpec,
    scenario: Scenario,
    controller_factory: Callable[[RobotSpec, int], Any],
    n_trials: int,
    seed: int = 0,
    jobs: int = 1,
    config: SimConfig = SimConfig(),
    plant_factory: Callable[[RobotSpec], Any] | None = None,
    progress: bool = True,
) -> list[TrialResult]:
    """Run ``n_trials`` trials of ``scenario`` in parallel (joblib, ``jobs`` processes).

    controller_factory(spec, seed) -> a fresh controller per trial; plant_factory(spec) -> a
    fresh plant (default :class:`NominalPlant`).  Results are ordered by trial index and do
    not depend on ``jobs``.
    """
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)) or n_trials < 1:
        raise ValueError(f"n_trials must be an integer >= 1, got {n_trials!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs == 0 or jobs < -1:
        raise ValueError(f"jobs must be a positive integer or -1 (all cores), got {jobs!r}")
    seeds = trial_seeds(seed, int(n_trials))
    tasks = [
        (spec, scenario, controller_factory, plant_factory, config, i, s, c) for i, (s, c) in enumerate(seeds)
    ]
    if jobs == 1:
        gen = (_one_trial(*a) for a in tasks)
    else:
        from joblib import Parallel, delayed

        gen = Parallel(n_jobs=int(jobs), return_as="generator")(delayed(_one_trial)(*a) for a in tasks)
    results: list[TrialResult] = []
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(
            TextColumn(f"[bold]{scenario.name}[/bold]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            transient=False,
        ) as bar:
            task = bar.add_task(scenario.name, total=len(tasks))
            for r in gen:
                results.append(r)
                bar.advance(task)
    else:
        results = list(gen)
    results.sort(key=lambda r: r.index)
    return results


# --------------------------------------------------------------------------------- outputs
def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")


def _controller_description(controller_factory: Any) -> Any:
    describe = getattr(controller_factory, "describe", None)
    if callable(describe):
        return describe()
    return {"controller": getattr(controller_factory, "__name__", type(controller_factory).__name__)}


def config_toml(controller_factory: Any, config: SimConfig, dt: float | None = None) -> str | None:
    """The run configuration as TOML that ``--config`` / :func:`load_config_file` reads back
    (``[mppi]``, ``[weights]``, ``[sim]``); None when the controller is not an :class:`MPPIFactory`.
    ``dt`` (s), when given, is written as the control period actually used."""
    import tomli_w

    if not isinstance(controller_factory, MPPIFactory):
        return None

    def clean(d: Mapping[str, Any]) -> dict[str, Any]:
        out = {}
        for k, v in d.items():
            if v is None:
                continue
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    mppi = clean(controller_factory.config.to_dict())
    mppi.pop("seed", None)  # per trial, from the run seed
    sim = clean(config.to_dict())
    if dt is not None:
        sim["dt"] = float(dt)
        mppi["dt"] = float(dt)
    header = (
        "# cwbc simulate run configuration (SI units). Re-run with: cwbc simulate --config config.toml ...\n"
        "# [mppi] seed is omitted: every trial's controller seed comes from the run seed (summary.json).\n"
    )
    return header + tomli_w.dumps({"mppi": mppi, "weights": clean(controller_factory.weights.to_dict()), "sim": sim})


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
    controller_factory: Callable[[RobotSpec, int], Any],
    n_trials: int,
    seed: int = 0,
    jobs: int = 1,
    config: SimConfig = SimConfig(),
    out: str | os.PathLike[str] | None = None,
    plant_factory: Callable[[RobotSpec], Any] | None = None,
    figures: bool = True,
    progress: bool = True,
    gif: bool = True,
) -> ScenarioResult:
    """Run one scenario's trials and, with ``out``, write ``summary.json``, ``trials.csv``
    (per-trial metrics), ``robot.toml``, ``config.toml`` (MPPI runs: loads back with
    :func:`load_config_file`), ``trial_XXX.npz`` and figures into that folder."""
    trials = run_trials(spec, scenario, controller_factory, n_trials, seed, jobs, config, plant_factory, progress)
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
        "reachability": {"total_unreachable_points": n_bad, "trials_with_unreachable_points": sum(
            1 for r in trials if r.metrics.get("unreachable_points", 0) > 0)},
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
    }
    extra_figures = []
    if getattr(scenario, "report", None) is not None:  # scenario keys and figures (teleop)
        extra_figures = list(scenario.report(trials, summary, Path(out) if (out is not None and figures) else None) or [])
    result = ScenarioResult(scenario.name, scenario.kind, trials, agg, summary)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for r in trials:
            save_npz_atomic(out / f"trial_{r.index:03d}.npz", **r.arrays)
        spec.to_toml(out / "robot.toml")
        _write_json(out / "summary.json", summary)
        write_text_atomic(out / "trials.csv", _metrics_csv(trials))
        cfg_text = config_toml(controller_factory, config, dt)
        if cfg_text is not None:
            write_text_atomic(out / "config.toml", cfg_text)
        result.out = out
        if figures:
            from .plots import scenario_figures

            result.figures = scenario_figures(trials, spec, out, gif=gif, settle_threshold=config.settle_threshold)
            result.figures += extra_figures
    return result


def simulate(
    spec: RobotSpec,
    scenario: str | Scenario,
    controller_factory: Callable[[RobotSpec, int], Any] | None = None,
    n_trials: int = 1,
    seed: int = 0,
    jobs: int = 1,
    config: SimConfig = SimConfig(),
    out: str | os.PathLike[str] | None = None,
    plant_factory: Callable[[RobotSpec], Any] | None = None,
    figures: bool = True,
    progress: bool = True,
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
            run_scenario(spec, sc, controller_factory, n_trials, seed, jobs, config, sub, plant_factory, figures,
                         progress, gif)
        )
    if multi and out is not None:
        out = Path(out)
        spec.to_toml(out / "robot.toml")
        _write_json(
            out / "summary.json",
            {
                "scenario": scenario if isinstance(scenario, str) else scenario.name,
                "n_trials": int(n_trials),
                "seed": int(seed),
                "config": results[0].summary["config"],
                "robot": spec.to_dict(),
                "scenarios": {r.scenario: {"folder": r.scenario, "aggregate": r.aggregate} for r in results},
            },
        )
    return results


# ----------------------------------------------------------------------------- config files
_CONFIG_TABLES = ("mppi", "weights", "sim")


def load_config_file(path: str | os.PathLike[str] | None, sim_overrides: Mapping[str, Any] | None = None) -> tuple[MPPIFactory, SimConfig]:
    """Read a run configuration TOML and return ``(MPPIFactory, SimConfig)``.

    The file may hold three tables, each optional: ``[mppi]`` (fields of
    ``cwbc.control.MPPIConfig``), ``[weights]`` (``cwbc.control.CostWeights``) and ``[sim]``
    (fields of :class:`SimConfig`).  ``sim_overrides`` (non-None values) replace ``[sim]``
    entries.  The control period is the controller's ``dt`` unless ``[sim] dt`` sets both.
    ``path=None`` gives the defaults.  Errors name the file and the table.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        import tomli as tomllib  # type: ignore[no-redef]
    from cwbc.control import CostWeights, MPPIConfig  # noqa: PLC0415

    data: dict[str, Any] = {}
    src = "defaults"
    if path is not None:
        src = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ValueError(f"config file {path} does not exist") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: malformed TOML: {exc}") from None
        unknown = set(data) - set(_CONFIG_TABLES)
        if unknown:
            raise ValueError(f"{path}: unknown table(s) {sorted(unknown)}; accepted: [mppi], [weights], [sim]")
        for t in _CONFIG_TABLES:
            if t in data and not isinstance(data[t], Mapping):
                raise ValueError(f"{path}: {t} must be a table ([{t}])")
    sim_d = dict(data.get("sim", {}))
    sim_d.update({k: v for k, v in (sim_overrides or {}).items() if v is not None})
    mppi_d = dict(data.get("mppi", {}))
    if sim_d.get("dt") is not None:
        if "dt" in mppi_d and float(mppi_d["dt"]) != float(sim_d["dt"]):
            raise ValueError(f"{src}: [sim] dt = {sim_d['dt']} and [mppi] dt = {mppi_d['dt']} differ; set one of them")
        mppi_d["dt"] = sim_d["dt"]
    try:
        cfg = MPPIConfig.from_dict(mppi_d)
    except ValueError as exc:
        raise ValueError(f"{src}: [mppi]: {exc}") from None
    try:
        w = CostWeights.from_dict(dict(data.get("weights", {})))
    except ValueError as exc:
        raise ValueError(f"{src}: [weights]: {exc}") from None
    names = {f.name for f in dataclasses.fields(SimConfig)}
    unknown = set(sim_d) - names
    if unknown:
        raise ValueError(f"{src}: [sim]: unknown setting(s) {sorted(unknown)}; accepted: {sorted(names)}")
    try:
        sim = SimConfig(**sim_d)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{src}: [sim]: {exc}") from None
    return MPPIFactory(cfg, w), sim
