"""One closed-loop trial: any plant, any controller, honest metrics.

One control step ``k = 0..N-1`` at time ``t_k = k dt``:

1. the controller gets the plant's actual actuation ``q_k``, the tip reference over its
   horizon ``p_ref(t_{k+1}) .. p_ref(t_{k+T})`` (T, 3), the shape reference where the
   scenario has one, and the obstacles over the horizon (their motion is known to it);
2. its command is checked (finite, inside the limits -- never clipped silently) and applied
   to the plant for ``dt``;
3. the plant's own backbone is read back and recorded at ``t_{k+1}``; the tip error is the
   distance between the *plant's* tip and ``p_ref(t_{k+1})``;
4. a controller with shape feedback (:class:`cwbc.control.ShapeSensing`) is told the measured
   backbone at its own sampling: the plant's, plus the shape sensor's noise
   (``SimConfig.sensor_noise``, from ``sensor_rng``).

So the recorded series have ``N = round(duration / dt)`` samples at ``t = dt, 2 dt, .. N dt``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import metrics as M
from ..control import Controller, ShapeSensing
from ..io import to_jsonable
from ..plant import NominalPlant, Plant
from ..references import check_reachability
from ..robot import RobotSpec
from .config import SimConfig
from .obstacles import sphere_clearance, to_controller_obstacles
from .scenarios import TrialSetup

__all__ = ["TrialResult", "run_trial"]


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


def _config_value(controller: Controller, name: str) -> Any:
    """A setting of the controller's ``config`` dataclass (dt, horizon, points per segment), or
    None when the controller has no config or the config does not set it."""
    cfg = getattr(controller, "config", None)
    return getattr(cfg, name, None) if cfg is not None else None


def _controller_pps(controller: Controller) -> int | None:
    for name in ("points_per_segment", "pps"):
        v = _config_value(controller, name)
        if v is not None:
            return int(v)
    return None


def run_trial(
    spec: RobotSpec,
    setup: TrialSetup,
    controller: Controller,
    plant: Plant | None = None,
    config: SimConfig = SimConfig(),
    index: int = 0,
    sensor_rng: np.random.Generator | None = None,
) -> TrialResult:
    """Run one closed-loop trial and compute its metrics.

    sensor_rng : the shape sensor's noise stream (required when ``config.sensor_noise > 0`` and
    the controller has shape feedback).

    Returns a :class:`TrialResult` whose ``arrays`` hold ``t (N,)``, ``q (N, nq)`` (plant),
    ``q_cmd (N, nq)``, ``tip (N, 3)``, ``tip_ref (N, 3)``, ``tip_error (N,)``,
    ``backbone (N, m, 3)``, ``step_time (N,)`` and, where present, ``shape_ref (m, 3)``,
    ``shape_error (N,)``, ``obstacles (N, k, 3)``, ``obstacle_radius (k,)``, ``clearance (N,)``.
    """
    if not isinstance(controller, Controller):
        raise ValueError(
            f"controller must be a cwbc.control.Controller (reset(seed=None), step(q, tip_ref, shape_ref=None, "
            f"obstacles=None), info), got {type(controller).__name__}"
        )
    plant = NominalPlant(spec, config.points_per_segment) if plant is None else plant
    ctrl_dt = _config_value(controller, "dt")
    dt = config.dt if config.dt is not None else (float(ctrl_dt) if ctrl_dt is not None else 0.05)
    if ctrl_dt is not None and abs(float(ctrl_dt) - dt) > 1e-12:
        raise ValueError(
            f"control period mismatch: the simulation runs at dt = {dt} s but the controller's config.dt = "
            f"{ctrl_dt} s; set them equal (e.g. dt in the [mppi] table of the config file)"
        )
    horizon = _config_value(controller, "horizon")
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
    shape_seq = setup.shape_reference  # time-varying shape reference (teleop)
    preview = bool(setup.preview)
    if shape_seq is not None:
        shape_all_ctrl = np.asarray(shape_seq.backbones(spec, t_all, ctrl_pps), dtype=float)
        shape_ref_rec = np.asarray(shape_seq.backbones(spec, t_all[1 : n + 1], pps), dtype=float)
    obs = setup.obstacles
    if obs is not None:
        centers_all = obs.centers(t_all)  # (n+T+1, k, 3)
        radius = obs.radius

    nq = spec.nq
    q_rec = np.empty((n, nq))
    qc_rec = np.empty((n, nq))
    tip_rec = np.empty((n, 3))
    bb_rec = np.empty((n, spec.n_segments * pps, 3))
    step_time = np.empty(n)
    clearance = np.empty(n)  # filled and recorded only when there are obstacles
    guide_weight = np.full(n, np.nan)  # the QP guide's share of MPPI's weight, where reported
    model_time = np.full(n, np.nan)
    solve_time = np.full(n, np.nan)

    sensor: ShapeSensing | None = controller if isinstance(controller, ShapeSensing) else None
    if sensor is not None and config.sensor_noise > 0 and sensor_rng is None:
        raise ValueError("sensor_noise > 0 needs a sensor_rng (the trial's noise stream)")
    controller.reset()
    plant.reset(np.asarray(setup.q0, dtype=float))
    bb0 = np.asarray(plant.backbone(pps), dtype=float)
    q = np.asarray(setup.q0, dtype=float).copy()
    for k in range(n):
        # preview=False: only the present reference (t_k), held over the horizon
        tip_ref = ref_all[k + 1 : k + 1 + T] if preview else ref_all[k]
        if shape_seq is not None:
            shape_ref_ctrl = shape_all_ctrl[k + 1 : k + 1 + T] if preview else shape_all_ctrl[k]
        obstacles = to_controller_obstacles(centers_all[k + 1 : k + 1 + T], radius) if obs is not None else None
        t0 = time.perf_counter()
        q_cmd = controller.step(q, tip_ref, shape_ref=shape_ref_ctrl, obstacles=obstacles)
        step_time[k] = time.perf_counter() - t0
        info = controller.info
        gw = getattr(info, "guide_weight", None)
        if gw is not None:
            guide_weight[k] = float(gw)
        # model evaluation and solver time, where reported: MPPI's backbone + Jacobian update; the
        # MPC's solver call, and the rest of its step (the model's x0 and J, the parameters)
        t_solve = float(getattr(info, "t_solve_s", np.nan))
        t_model = getattr(info, "t_jacobian_s", None)
        model_time[k] = float(t_model) if t_model is not None else float(getattr(info, "t_step_s", np.nan)) - t_solve
        solve_time[k] = t_solve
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
        if sensor is not None:
            seen: np.ndarray = np.array(plant.backbone(sensor.points_per_segment), dtype=np.float64)
            if config.sensor_noise > 0:
                assert sensor_rng is not None
                seen += sensor_rng.normal(0.0, config.sensor_noise, seen.shape)
            sensor.observe_shape(q, seen)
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
    if not np.all(np.isnan(guide_weight)):
        metrics["guide_weight_median"] = float(np.nanmedian(guide_weight))
        metrics["guide_weight_below_half"] = float(np.mean(guide_weight < 0.5))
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
    if "guide_weight_median" in metrics:
        arrays["guide_weight"] = guide_weight
    for name, series in (("model_time", model_time), ("solve_time", solve_time)):
        if not np.all(np.isnan(series)):
            arrays[name] = series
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
    hook = setup.metrics_hook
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
        params=to_jsonable(dict(setup.params)),
        reachability=reach,
        reference=to_jsonable(setup.reference.describe()),
    )
