"""One navigation trial: the closed loop of perception, the assisted controller (or the joystick
operator), the safety filter, the wall and the insertion stage, from the trachea entrance to one
target, with its record and log (:func:`run_trial`)."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...control import (
    MPPI,
    Controller,
    CostWeights,
    JacobianPD,
    ManagedController,
    ModeSettings,
    MPPIConfig,
    PDConfig,
    TaskManager,
)
from ...control.baselines import TipMPPI
from ...control.interface import BackboneModel
from ...robot import RobotSpec
from ..airway import Airway
from ..airway.registration import misregister, registration_displacement
from ..camera import MonocularDepth, PinholeCamera
from ..insertion import ContactMonitor, InsertionStage
from ..lumen import ClassicalLumenDetector, LumenDetector
from .assisted import TASK_SETTINGS, InsertionPolicy, MovingWall, _centring, barrier_lift, follow_the_leader
from .config import NavigationConfig, _min_lead, check_mode_task, is_assisted, with_extension_limit
from .joystick import JoystickOperator, TipSteering
from .perception import Perception, RouteGuide, _branch_at
from .plant import AirwayPlant, ShapeCorrectedModel, _compliant_step, _wall_blocks, compliant_wall_grid
from .reregistration import CameraReregistration
from .safety import _shield

__all__ = ["TargetResult", "run_trial", "trial_roadmap", "REGISTRATION_STREAM"]

#: The misregistration of a trial's roadmap is drawn from ``SeedSequence([*seeds,
#: REGISTRATION_STREAM])``: the same for every mode of a (seed, target), and for every copy of
#: an ensemble (they share the trial's seeds).
REGISTRATION_STREAM = 4


@dataclass
class TargetResult:
    """One trial's record (the summary entry) and its log."""

    record: dict[str, Any]
    log: dict[str, np.ndarray]
    frames: list[dict[str, Any]] = field(default_factory=list)


def trial_roadmap(
    airway: Airway, config: NavigationConfig, seeds: tuple[int, int, int]
) -> tuple[Airway, dict[str, Any]]:
    """The CT roadmap a trial navigates by: ``airway`` misregistered by
    ``config.registration_error`` (:func:`~cwbc.broncho.airway.registration.misregister`, drawn
    from ``SeedSequence([*seeds, REGISTRATION_STREAM])``; ``airway`` itself when it is 0), and
    the record of the transform."""
    ss = np.random.SeedSequence([*(int(s) for s in seeds), REGISTRATION_STREAM])
    return misregister(airway, config.registration_error, ss)


def run_trial(
    airway: Airway,
    spec: RobotSpec,
    target: str,
    mode: str,
    task: str,
    config: NavigationConfig | None,
    seeds: tuple[int, int, int],
    detector: LumenDetector | None = None,
    keep_frames: bool = False,
    model: BackboneModel | str | os.PathLike[str] | None = None,
    q0: ArrayLike | None = None,
) -> TargetResult:
    """Drive the robot from the trachea entrance to ``target``; see :mod:`cwbc.broncho.navigation`.

    seeds : the trial's random streams (controller, camera, operator), e.g. from
        :func:`cwbc.broncho.navigation.study.trial_seeds`; the perception noise (every mode)
        and the operator's motor noise draw from the operator's stream, the roadmap's
        misregistration (``config.registration_error``) from :data:`REGISTRATION_STREAM`.
    detector : a :class:`~cwbc.broncho.lumen.LumenDetector` (default the classical one).
    keep_frames : keep up to ``config.log_frames`` camera frames (for figures).
    model : the assisted controller's model of the robot (MPPI and safety filter): None, the
        kinematic model; or a learned model such as :class:`cwbc.learn.HybridModel` (trained on
        the plant, e.g. ``cwbc train-residual``) or a path to its folder.  With
        ``shape_feedback`` it is corrected by the measured shape's offset like the kinematic model.
    q0 : the initial actuation, shape (nq,), metres, inside the limits (with the extension limit
        applied) [None: the straight body, ``spec.zero()``].  An ensemble's perturbed copies
        start from ``q0 = zero + a 1e-9 m perturbation``
        (:mod:`~cwbc.broncho.navigation.ensemble`).
    """
    cfg = NavigationConfig() if config is None else config
    check_mode_task(mode, task)
    spec = with_extension_limit(spec, cfg.extension_limit)
    tgt = airway.target(target)
    s_ctrl, s_cam, s_op = seeds
    rng_op = np.random.default_rng(s_op)
    # the CT roadmap (route guide, controller, safety filter, trail centring); ``airway`` stays
    # the truth (contacts, clearance, reaching, the camera)
    roadmap, registration = trial_roadmap(airway, cfg, seeds)

    body_r = float(spec.plant.rod_radius)
    route = airway.path_to(tgt.branch)
    guide = RouteGuide(roadmap, target, cfg.final_approach)
    end_r = float(airway.branch(tgt.branch).radius[-1])
    reach_r = cfg.reach_fraction * end_r

    stage = InsertionStage(spec, min_lead=_min_lead(spec, cfg))
    # the truth; the controller has its own model.  Compliant wall: the body meets the true airway
    true_wall = compliant_wall_grid(airway, route) if cfg.wall == "compliant" else None
    plant = AirwayPlant(spec, cfg.plant, cfg.gravity, cfg.wall, true_wall)
    q = spec.zero() if q0 is None else spec.check(np.array(q0, dtype=float, copy=True), "q0")
    if q.shape != (spec.nq,):
        raise ValueError(f"q0 must have shape ({spec.nq},), got {q.shape}")
    if isinstance(model, (str, os.PathLike)):
        from ...learn import load_cached

        model = load_cached(str(model))
    # shape sensing: the measured body's offset from the model corrects the controller's model
    feedback = cfg.shape_feedback and not (plant.is_model and model is None)
    corrected = ShapeCorrectedModel(spec, model) if (feedback or model is not None) else None
    monitor = ContactMonitor(airway, body_r, release=cfg.release, episode_gap=cfg.episode_gap)
    camera = PinholeCamera(width=cfg.image_size, height=cfg.image_size, fov_deg=cfg.camera_fov_deg)
    mono = MonocularDepth(**dict(cfg.monocular or {}))
    detector = detector or ClassicalLumenDetector()
    perception = Perception(airway, camera, mono, detector, s_cam, cfg.max_selection_angle_deg)

    roadmap_wall = roadmap.sdf_grid(route, spacing=cfg.wall_grid_spacing)  # the roadmap's wall along the route
    wall = roadmap_wall  # as the navigation uses it: moved back by the re-registration's offset
    rereg = None
    if cfg.reregistration and is_assisted(mode):
        rereg = CameraReregistration(
            roadmap,
            camera,
            blur_px=mono.blur_sigma_px,
            prior_sd=cfg.reregistration_prior,
            memory=cfg.reregistration_memory,
        )
    offset = np.zeros(3)  # the roadmap's estimated offset from the patient near the tip (m)
    T = cfg.horizon
    if is_assisted(mode):
        ts = TASK_SETTINGS[task]
        weights = CostWeights(
            clearance=body_r + cfg.clearance_extra,
            segment_shape_scale=tuple([1.0] * (spec.n_segments - 1) + [cfg.distal_shape_scale]),
        )
        # one sampling iteration: the navigation was tuned and measured with it; the second
        # iteration (MPPIConfig.iterations = 2, the default since the obstacle study) costs 3x
        # per step along the wall and has not been judged on the airways yet
        mppi_cfg = MPPIConfig(samples=cfg.samples, horizon=T, dt=cfg.dt, seed=s_ctrl, iterations=1)
        # assisted-tip: the tip-only MPPI (no shape term; it drops the obstacle too), the rest of
        # the pipeline unchanged
        mppi = (TipMPPI if mode == "assisted-tip" else MPPI)(spec, mppi_cfg, weights, model=corrected)
        settings = ModeSettings(
            clearance_extra=cfg.clearance_mode_extra, rate_limit=cfg.rate_limit, **dict(ts.get("manager", {}))
        )
        manager = TaskManager(spec, weights, settings, dt=cfg.dt, modes=ts["modes"])
        ctrl: Controller = ManagedController(mppi, manager)
        policy: InsertionPolicy | None = ts["insertion"]
        shield = None if cfg.shield_margin is None else cfg.shield_margin + float(ts.get("shield_extra", 0.0))
        operator: JoystickOperator | None = None
    else:
        ctrl = JacobianPD(spec, PDConfig(dt=cfg.dt, horizon=T, kp=0.8 / cfg.dt))  # 80 % of the error per step
        operator = JoystickOperator(cfg.joystick, cfg.dt, rng_op)
        steering = TipSteering(spec, cfg.joystick, cfg.dt)
        policy = None

    pps_c = cfg.contact_points_per_segment
    n_steps = int(round(cfg.time_limit / cfg.dt))
    cam_every = max(1, int(round(cfg.camera_period / cfg.dt)))
    # speed: the insertion the stage made (m/s); speed_request: what the policy (assisted,
    # negative while backing off) or the operator (joystick) asked for, before the safety filter
    # and the wall: where they differ, the step was held back; speed_filtered: what the safety
    # filter passed (the request where there is none); lead_room: how far (m) the base could
    # still advance before it comes ``min_lead`` behind the trail's end (0: the tip does not
    # lead, and the stage holds the insertion however fast it is asked); mppi_cost: the MPPI's
    # smallest sampled cost (assisted; NaN otherwise): at or above the barrier's height
    # (CostWeights.w_obs) every sample came within the barrier's clearance, and the step only
    # minimized the violation, whatever the references asked
    log: dict[str, list[Any]] = {
        k: []
        for k in (
            "t",
            "q",
            "base",
            "backbone",
            "clearance",
            "in_contact",
            "in_episode",
            "speed",
            "speed_request",
            "speed_filtered",
            "lead_room",
            "mppi_cost",
            "goal",
            "tip",
        )
    }
    if rereg is not None:
        log["reregistration_offset"] = []
    frames: list[dict[str, Any]] = []
    goal = stage.direction.copy()
    reached = False
    stuck = backing = t_seen = heading_until = 0.0
    unsolved = 0  # compliant wall: steps whose commanded body the contact solver found no equilibrium for
    t = 0.0
    tip_path = 0.0
    last_tip = None
    last_chosen_branch = None
    wall_t = time.perf_counter()
    for k in range(n_steps + 1):
        t = k * cfg.dt
        X, Rs = plant.body_world(stage, q, pps_c, frames=True)
        tip, tip_R = X[-1], Rs[-1]
        if last_tip is not None:
            tip_path += float(np.linalg.norm(tip - last_tip))
        last_tip = tip
        c = monitor.update(X, t)
        p_b, R_b = stage.pose()
        Tb = np.eye(4)
        Tb[:3, :3], Tb[:3, 3] = R_b, p_b
        log["t"].append(t)
        log["q"].append(q.copy())
        log["base"].append(Tb)
        log["backbone"].append(X)
        log["clearance"].append(c)
        log["in_contact"].append(monitor.in_contact)
        log["in_episode"].append(monitor.episodes.active)
        log["tip"].append(tip)
        if rereg is not None:
            log["reregistration_offset"].append(offset.copy())
        if np.linalg.norm(tip - tgt.point) <= reach_r and airway.signed_distance(tip) > 0:
            reached = True
            log["speed"].append(0.0)
            log["speed_request"].append(0.0)
            log["speed_filtered"].append(0.0)
            log["lead_room"].append(stage.lead_room())
            log["mppi_cost"].append(math.nan)
            log["goal"].append(goal.copy())
            break
        if k == n_steps:
            log["speed"].append(0.0)
            log["speed_request"].append(0.0)
            log["speed_filtered"].append(0.0)
            log["lead_room"].append(stage.lead_room())
            log["mppi_cost"].append(math.nan)
            log["goal"].append(goal.copy())
            break

        # perception at the camera rate
        if k % cam_every == 0:
            desired = guide.desired(tip + offset)  # the tip as the (re-registered) roadmap sees it
            # the same perception noise in every mode (the operator's stream: in the joystick
            # mode it interleaves with the motor noise as it always has)
            noise = (rng_op, cfg.perception_noise_px) if cfg.perception_noise_px > 0 else None
            obs = perception.observe(t, tip, tip_R, desired, pixel_noise=noise)
            if rereg is not None:
                offset = rereg.update(t, tip, tip_R, obs.estimate)
                wall = roadmap_wall.translated(-offset)
            # the chosen lumen's bearing; with no opening in view toward the route the previous
            # goal is kept for ``goal_hold`` s (the roadmap's straight line to the next branch
            # cuts corners), then the roadmap's direction is used until an opening is seen again
            new_goal = None
            if obs.goal_world is not None:
                new_goal, t_seen = obs.goal_world, t
            elif t - t_seen > cfg.goal_hold:
                new_goal = desired
            if new_goal is not None:  # low-pass (time constant goal_tau): one noisy frame does not swing the tip
                a = 1.0 - math.exp(-cfg.camera_period / cfg.goal_tau) if is_assisted(mode) else 1.0
                goal = (1.0 - a) * goal + a * new_goal
                goal /= np.linalg.norm(goal)
            if operator is not None:
                operator.perceive(obs)
            if keep_frames and len(frames) < cfg.log_frames:
                here = _branch_at(airway, tip, route)
                if here != last_chosen_branch or k == 0:
                    frames.append(
                        {
                            "t": t,
                            "branch": here,
                            "intensity": obs.frame.intensity,
                            "estimate": obs.estimate,
                            "detections": obs.detections,
                            "chosen": obs.chosen,
                        }
                    )
                    last_chosen_branch = here

        if policy is not None:  # assisted (the joystick mode has no insertion policy)
            x_b = plant.backbone(q, mppi.pps, stage.R, stage.p)  # the body's shape (measured)
            if feedback and corrected is not None:
                corrected.measure(q, x_b, mppi.pps)
            tip_t = tip_R[:, 2]
            room = float(wall(X).min()) - body_r  # the body's smallest clearance on the roadmap
            v = policy.speed(room, float(tip_t @ goal))
            if backing > 0:  # backing off after being stuck
                backing -= cfg.dt
                v = -policy.back_off_speed
            # follow the leader over the horizon; retrying after a back-off, the tip points at the goal
            tip_ref, shape_ref, P_t, R_t = follow_the_leader(
                stage, spec, cfg, wall, x_b, tip, tip_t, goal, v, body_r, heading=t < heading_until
            )
            barrier_wall = wall
            if cfg.barrier_follow is not None:  # the barrier's clearance follows the body in tight places
                w_now = manager.weights
                zone = w_now.clearance + w_now.clearance_margin - body_r
                lift = barrier_lift(room, zone, 0.0 if shield is None else shield, cfg.barrier_follow)
                if lift > 0:
                    barrier_wall = wall.raised(lift)
            q_cmd = ctrl.step(q, tip_ref, shape_ref=shape_ref, obstacles=MovingWall(barrier_wall, P_t, R_t))
            v_req = v  # what the policy asked for: the filter holding it back is being stuck too
            if shield is not None:
                q_cmd, v = _shield(
                    stage,
                    wall,
                    spec,
                    q,
                    spec.clip(q_cmd),
                    v,
                    cfg.dt,
                    body_r,
                    shield,
                    mppi.pps,
                    repair=cfg.rate_limit * cfg.dt,
                    body=corrected,
                )
        elif operator is not None:  # joystick
            omega, v = operator.command()
            # the lever bends the tip; the passive shaft lies along the trail (no shape plan, no wall)
            q_cmd = steering.command(q, stage, tip_R, omega)
        v_filtered, lead_room = v, stage.lead_room()
        if cfg.wall == "compliant":  # the wall deflects the body instead of stopping it
            q_new, adv, refused = _compliant_step(stage, plant, q, spec.clip(q_cmd), v * cfg.dt, pps_c)
            unsolved += refused  # no equilibrium found for the commanded step: (part of) it not taken
        else:
            q_new, adv = _wall_blocks(
                stage, monitor, spec, q, spec.clip(q_cmd), v * cfg.dt, c, cfg.max_penetration, pps_c, plant
            )
        if operator is not None:
            operator.feedback(v * cfg.dt, adv)
        elif policy is not None and v_req > 0 and adv < 0.25 * v_req * cfg.dt:
            stuck += cfg.dt  # the insertion could not move (wall, filter, or a tip that does not lead)
            if stuck >= policy.stuck_time:
                backing, stuck = policy.back_off_time, 0.0
                heading_until = t + policy.back_off_time + cfg.heading_hold  # the retry aims the tip
        else:
            stuck = 0.0
        log["speed"].append(adv / cfg.dt)
        log["speed_request"].append(v_req if operator is None else v)
        log["speed_filtered"].append(v_filtered)
        log["lead_room"].append(lead_room)
        info = mppi.info if policy is not None else None
        log["mppi_cost"].append(float(info.cost_min) if info is not None else math.nan)
        log["goal"].append(goal.copy())
        q = plant.apply(q_new)
        Xn, Rn = stage.backbone_world(q, 1, frames=True) if plant.is_model else plant.body_world(stage, q, pps_c, True)
        tip_rec = Xn[-1]
        if is_assisted(mode) and cfg.trail_centring > 0:  # the shaft's path keeps some room
            tip_rec = tip_rec + _centring(wall, tip_rec, body_r, cfg.trail_centring)
        stage.record_tip(tip_rec, Rn[-1][:, 2])
        if operator is not None:  # pulled back, the scope's path ahead of its tip is open again
            stage.trail.truncate(stage.s_base + float(spec.lengths(q).sum()))

    rec = {
        "name": target,
        "reached": bool(reached),
        "contact_episodes": int(monitor.episodes.count),
        "wall_contacts": int(monitor.contacts),
        "max_penetration_m": float(monitor.max_penetration),
        "min_clearance_m": float(monitor.min_clearance),
        "time_s": float(t),
        "path_length_m": float(tip_path),
        "final_tip_error_m": float(np.linalg.norm(log["tip"][-1] - tgt.point)),
        "steps": len(log["t"]),
        "wall_time_s": time.perf_counter() - wall_t,
        "unsolved_steps": int(unsolved),
        "route": route,
        "registration": registration,
    }
    if rereg is not None:  # the estimate against the true offset of the roadmap at the final tip
        true_off = registration_displacement(registration["rotation"], registration["translation_m"], log["tip"][-1])
        rec["reregistration"] = {
            "offset_m": offset.tolist(),
            "true_offset_m": true_off.tolist(),
            "error_m": float(np.linalg.norm(offset - true_off)),
            "frames": int(rereg.frames),
        }
    arrays = {k: np.asarray(v) for k, v in log.items()}
    arrays["body_radius"] = np.asarray(body_r)
    arrays["target_point"] = np.asarray(tgt.point)
    return TargetResult(rec, arrays, frames)
