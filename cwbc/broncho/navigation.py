"""Navigation trials in the airway phantom: joystick-only tele-operation vs assisted navigation.

One trial drives the robot from the trachea entrance to one of the 18 segmental targets.  Both
modes share the robot, the insertion stage (:mod:`cwbc.broncho.insertion`), the tip camera with
its simulated monocular depth (:mod:`cwbc.broncho.camera`) and the lumen detector
(:mod:`cwbc.broncho.lumen`); they differ in who closes the loop.

The operator's choice (both modes)
----------------------------------
The operator knows the route to the target on the pre-operative (CT) roadmap -- the phantom's
centrelines -- and, at every camera frame, picks the detected opening whose bearing is closest
to the direction from the tip to the far end of the route's *next* branch (:class:`RouteGuide`;
the target itself in the last branch or within ``final_approach``).  That is the issue's "the
operator chooses the target lumen (scripted by the route to the target region)".  No detection
within ``max_selection_angle_deg`` of it: nothing is chosen.  Only bearings are used: the
monocular depth's scale is unknown (see :mod:`cwbc.broncho.lumen`).

Assisted (the framework)
------------------------
perception -> planned path -> whole-body MPPI with the airway wall as obstacle -> task manager:

* the goal direction is the chosen lumen's bearing (world frame), low-passed over ``goal_tau``;
  with no opening chosen for ``goal_hold`` seconds the roadmap's direction replaces it;
  :func:`cwbc.broncho.lumen.plan_path` plans a smooth path of ``lookahead`` metres from the tip,
  tangent to the tip, arriving along the goal direction;
* follow the leader: the shape reference is "the current body, then the planned path", sampled
  at the backbone's arc lengths scaled to the rest length plus ``tip_lead``, slid forward by the
  insertion over the horizon; the tip reference is its last point, pulled up the roadmap's
  wall-distance gradient when the tip has less than ``centre_clearance`` of room; backing off,
  the reference slides back along the body's own path onto the trail behind the base
  (:func:`_follow_reference`), so a retreat asks for no new shape;
* during a back-off (below) and for ``heading_hold`` (15 s) after it, the last ``heading_length``
  (30 mm) of the shape reference is turned onto the line through the tip reference along the
  goal direction: the retry asks the tip to point at the chosen lumen, which the plain
  reference does not;
* the base moves along the trail over the horizon (:meth:`InsertionStage.predict`): references
  and obstacle are expressed in each step's base frame (:class:`MovingWall`);
* the obstacle is the lumen wall of the route's branches from the roadmap (the other branches are
  tissue: conservative), on a 1.5 mm grid (:meth:`cwbc.broncho.Airway.sdf_grid`); the barrier
  keeps every cost point ``body_radius + clearance_extra`` from it (plus CostWeights' 1 mm
  margin);
* a :class:`cwbc.control.TaskManager` applies the task (balanced, clearance, advance) to the MPPI
  weights and caps the actuation rate (``rate_limit``); the insertion speed follows the task's
  :class:`InsertionPolicy`: full speed where the body has room and the tip is aligned with the
  goal, slower near the wall and in turns, backing off when stuck;
* a safety filter (:func:`_shield`) checks the MPPI's command and the insertion against the same
  roadmap wall before they are sent: of the command scaled by 1, 1/2, 1/4, 0 and the insertion
  by 1, 1/2, 0 it sends the step with the most progress that keeps the body ``shield_margin``
  (0.5 mm; plus the clearance task's extra) from the wall, or at least no closer than it is.
  MPPI's barrier is a cost, so a sampled command can still graze the wall; the filter is what
  turns grazes into zero contacts (measured: 9 contacts on LB1+2 without it, 0 with it).  When
  only standing still passes, the filter steps the actuation up the gradient of the body's
  clearance instead (a body within the margin would otherwise freeze there), and a held-back
  insertion counts as stuck, so the stage backs off and tries again;
* the tip positions that draw the trail (the path the base will follow) are pulled toward the
  lumen's centre when they have less than ``trail_centring`` (3 mm) of room from the roadmap's
  wall, so the shaft does not ride along the wall where the tip passed close to it;
* the insertion stage keeps the base at least the shortest body length behind the trail's end
  (``min_lead``), so pushing the base cannot fold the body behind a tip that does not advance;
* the segments' extensions are limited to ``extension_limit`` (10 mm,
  :func:`with_extension_limit`): the planned path always reaches the full body length, and a body
  shortened below the stage's lead would stop drawing the trail.

Joystick only
-------------
A human operator model (:class:`JoystickOperator`) looks at the same camera image and bends the
*tip* toward the chosen lumen (a tip-tangent rate resolved over the segments by damped least
squares, weighted toward the distal segment like a bronchoscope's bending section: no shape, no
wall, no whole-body awareness) while pushing the insertion at a speed that depends on how
centred the lumen is, pulling back on red-out or when stuck.  See :class:`JoystickParams` for its
parameters and their sources.

Metrics (per trial; :class:`~cwbc.broncho.insertion.ContactMonitor` against the **whole** tree,
exact distances, ``contact_points_per_segment`` points per segment): ``reached`` (the tip within
``reach_fraction`` of the target branch's end radius from the target point before
``time_limit``), ``wall_contacts`` (rising edges of body clearance < 0), ``time_s`` (simulated
seconds to reach, or the time limit), ``path_length_m`` (distance travelled by the tip),
``min_clearance_m`` (smallest body-surface-to-wall distance).

The plant (:class:`AirwayPlant`, ``NavigationConfig.plant``) is quasi-static: by default the
kinematic model itself (the controller's own model, so the controller's only errors are the
roadmap's and the perception's), or the Cosserat rod of :mod:`cwbc.plant.cosserat` (the robot
description's material and tendon coupling, under gravity with the patient supine): its tip lies
4-7 mm from the model's.  The metrics, the camera, the trail and the wall see the plant's body.
The assisted mode measures the body's shape (shape sensing, e.g. a fibre-Bragg or EM-tracked
bronchoscope) and corrects its model by the measured offset (:class:`ShapeCorrectedModel`,
``shape_feedback``); the model can be a learned one (``navigate_target(model=...)``, ``cwbc
broncho navigate --model DIR``: the paper's residual, trained on the plant with
``robots/broncho-supine.toml``).  The joystick operator sees only the camera.  The wall is
rigid to first order: a step that would push the body more than ``max_penetration`` (1 mm, the
give of the mucosa) into the wall, and deeper than it already is, is not taken
(:func:`_wall_blocks`); contacts are counted, not simulated as forces.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .._checks import check_int, check_number
from ..io import save_npz_atomic, write_text_atomic
from ..model import backbone as model_backbone
from ..robot import RobotSpec
from ..control.obstacles import SDFObstacle as _SDFObstacle
from .airway import TARGET_NAMES, Airway
from .insertion import ContactMonitor, InsertionStage

__all__ = [
    "MODES",
    "PLANTS",
    "TASKS",
    "AirwayPlant",
    "ShapeCorrectedModel",
    "InsertionPolicy",
    "JoystickParams",
    "NavigationConfig",
    "Observation",
    "Perception",
    "JoystickOperator",
    "TargetResult",
    "navigate_target",
    "run_navigation",
]

MODES = ("assisted", "joystick")
TASKS = ("balanced", "clearance", "advance")
PLANTS = ("nominal", "cosserat")


@dataclass(frozen=True)
class InsertionPolicy:
    """Insertion speed of the assisted mode, per task.

    ``v = v_max * f_clear * f_align`` with ``f_clear = clip(c / slow_clearance, min_fraction, 1)``
    (c the body's clearance from the route wall of the roadmap, m) and ``f_align =
    clip((cos a - cos(turn_angle)) / (1 - cos(turn_angle)), min_fraction, 1)`` (a the angle between
    the tip tangent and the goal direction): slow down near the wall and while the tip turns.
    When the insertion could not move for ``stuck_time`` (the wall blocks it, see
    :func:`_wall_blocks`, the safety filter holds it back, or the tip does not lead), the stage
    backs off at ``back_off_speed`` for ``back_off_time`` (the shape reference sliding back along
    the body's own path, :func:`_follow_reference`) and the controller tries again from there.
    """

    v_max: float = 0.015
    slow_clearance: float = 0.002
    turn_angle_deg: float = 60.0
    min_fraction: float = 0.4
    stuck_time: float = 1.0
    back_off_time: float = 1.0
    back_off_speed: float = 0.01

    def __post_init__(self) -> None:
        object.__setattr__(self, "v_max", check_number(self.v_max, "v_max", strict=True))
        object.__setattr__(self, "slow_clearance", check_number(self.slow_clearance, "slow_clearance", strict=True))
        a = check_number(self.turn_angle_deg, "turn_angle_deg", strict=True)
        if a >= 90:
            raise ValueError(f"turn_angle_deg must be in (0, 90), got {a}")
        object.__setattr__(self, "turn_angle_deg", a)
        f = check_number(self.min_fraction, "min_fraction", strict=True)
        if f > 1:
            raise ValueError(f"min_fraction must be in (0, 1], got {f}")
        object.__setattr__(self, "min_fraction", f)
        for name in ("stuck_time", "back_off_time", "back_off_speed"):
            object.__setattr__(self, name, check_number(getattr(self, name), name, strict=True))

    def speed(self, clearance: float, cos_angle: float) -> float:
        fc = min(1.0, max(self.min_fraction, clearance / self.slow_clearance))
        c0 = math.cos(math.radians(self.turn_angle_deg))
        fa = min(1.0, max(self.min_fraction, (cos_angle - c0) / (1.0 - c0)))
        return self.v_max * fc * fa


#: The assisted tasks: what the task manager does to the MPPI (``clearance_extra`` m added to the
#: barrier and the safety filter's margin, weight multipliers; see cwbc.control.task_manager), the
#: insertion policy, and ``manager``: ModeSettings fields for this robot in the airway.  Advance
#: keeps the balanced weights (the task manager's default x0.02 on the shape term lets the body cut
#: the airway's corners) and advances by speed: the full actuation rate, 20 mm/s insertion, slowing
#: only within 1 mm of the wall and in turns beyond 75 degrees.
TASK_SETTINGS: dict[str, dict[str, Any]] = {
    "balanced": {"modes": (), "insertion": InsertionPolicy()},
    "clearance": {"modes": ("clearance",), "insertion": InsertionPolicy(slow_clearance=0.004), "shield_extra": 0.0005},
    "advance": {"modes": ("advance",), "insertion": InsertionPolicy(v_max=0.02, slow_clearance=0.001, turn_angle_deg=75.0),
                "manager": {"advance_tip_scale": 1.0, "advance_shape_scale": 1.0, "advance_u_scale": 1.0}},
}


@dataclass(frozen=True)
class JoystickParams:
    """The human operator model of the joystick-only mode (SI units).

    reaction_delay : 0.25 s -- visuo-motor delay of a human in compensatory tracking, 0.2-0.3 s
        (McRuer & Jex, "A review of quasi-linear pilot models", IEEE Trans. HFE 8(3), 1967: the
        crossover model's effective delay; simple visual reaction times are 0.2-0.25 s).
    bandwidth_hz : 1.0 Hz -- first-order low-pass on the joystick deflection: humans track with a
        crossover frequency of about 0.5-1.5 Hz (McRuer & Jex 1967).
    steer_gain : 0.8 1/s -- bending rate of the tip (rad/s of its tangent) per radian of the
        lumen's offset from the image centre: a lumen 30 degrees off is turned toward at 24 deg/s,
        i.e. centred with a time constant of about 1.25 s (our choice; 2.0 1/s, or a camera frame
        every 0.1 s instead of 0.4 s, did not reach more targets: 0 of 4 tried, as with 0.8;
        ``examples/broncho_joystick_variants.py``).
    damping / max_step : the joystick's bending command is resolved over the segments by damped
        least squares on the tip-tangent Jacobian (damping 0.05 rad, at most 1 mm per actuation
        entry and step), weighted toward the distal segment like a bronchoscope's bending
        section: each segment is ``proximal_mobility`` (0.3) times as mobile as the next one.
    motor_noise : 0.15 -- signal-dependent motor noise, the standard deviation of the deflection
        noise as a fraction of the deflection (Harris & Wolpert, Nature 394, 1998: noise grows
        with the command; 10-20 % is typical of hand movements), plus ``motor_noise_floor``
        0.02 rad/s of constant tremor-like noise.
    perception_noise_px : 2.0 px -- error of the operator's estimate of the lumen centre.
    v_max : 0.015 m/s -- insertion speed with the lumen centred (same as the assisted mode's).
    centred_deg / off_deg : full insertion speed with the lumen within 15 degrees of the image
        centre, ``slow_fraction`` (0.3) of it beyond 35 degrees (linear in between).
    near_wall_ratio / wall_gain : when the nearest tenth of the image is closer than 0.5 x the
        frame's median depth (a wall close on one side; a scale-free test), the aim moves away from
        that region's direction by ``wall_gain`` (0.5) x its angular offset: lumen centring.
    retract_speed / retract_time : the operator pulls back at 5 mm/s for 2.0 s when no opening
        is in view ("red-out": the wall fills the image; the usual reaction) or the lens touches
        the wall, or after pushing ``stuck_time`` (1.0 s) without the insertion moving; every
        further attempt that sticks (without 2 cm of progress in between) pulls back one
        ``retract_time`` longer, up to 4x.
    """

    reaction_delay: float = 0.25
    bandwidth_hz: float = 1.0
    steer_gain: float = 0.8
    motor_noise: float = 0.15
    motor_noise_floor: float = 0.02
    damping: float = 0.05
    max_step: float = 0.001
    proximal_mobility: float = 0.3
    perception_noise_px: float = 2.0
    v_max: float = 0.015
    centred_deg: float = 15.0
    off_deg: float = 35.0
    slow_fraction: float = 0.3
    retract_speed: float = 0.005
    retract_time: float = 2.0
    stuck_time: float = 1.0
    near_wall_ratio: float = 0.5
    wall_gain: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_number(getattr(self, f.name), f"JoystickParams.{f.name}"))
        if self.bandwidth_hz <= 0:
            raise ValueError(f"JoystickParams.bandwidth_hz must be > 0, got {self.bandwidth_hz}")
        if not self.centred_deg < self.off_deg < 90:
            raise ValueError("JoystickParams needs 0 <= centred_deg < off_deg < 90")
        for name in ("slow_fraction",):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"JoystickParams.{name} must be in (0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class NavigationConfig:
    """Settings of a navigation trial (SI units; defaults in brackets).

    dt : control period [0.05 s].  time_limit : a trial that has not reached its target after
    this many simulated seconds fails [100 s].  camera_period : seconds between camera frames
    [0.4 s].  lookahead : length of the planned path [0.04 m].  final_approach : within this
    distance of the target the desired direction is the target itself [0.06 m].
    max_selection_angle_deg [50].  reach_fraction : reached when the tip is within this fraction
    of the target branch's end radius of the target point [0.5].  clearance_extra : the assisted
    barrier keeps every cost point ``body_radius + clearance_extra`` from the roadmap's wall
    [0.001 m; CostWeights' own 1 mm margin adds to it].  tip_lead : the shape reference's length
    beyond the rest length [0.008 m].  centre_clearance : below this much room the tip reference
    is pulled toward the lumen's centre [0.004 m].  goal_hold / goal_tau : seconds without a chosen
    opening before the roadmap's direction is used [1.0], and the goal's low-pass time constant
    [0.5].  rate_limit : the task manager's actuation rate limit [0.01 m/s; the tip moves ~13 mm
    per mm of base cable].  distal_shape_scale : the shape term's weight on the distal segment,
    which carries the planned path's turn toward the goal (the tip's heading) [10.0].
    clearance_mode_extra : what the clearance task adds to the barrier (the task manager's
    ``clearance_extra``) [0.0005 m: the segmental bronchi leave only 2-6 mm per side; 1.5 mm made
    the barrier infeasible there, +129 % contacts in the study].
    wall_grid_spacing : of the roadmap wall's grid [0.0015 m].
    samples / horizon : MPPI [500, 10].  camera_fov_deg / image_size : tip camera [100 degrees,
    128 px].  monocular : parameters of :class:`cwbc.broncho.camera.MonocularDepth` [None: its
    defaults].  joystick : :class:`JoystickParams`.  release : contact hysteresis [5e-4 m].
    max_penetration : the wall's give before it stops the body [0.001 m].  shield_margin : the
    assisted mode's safety filter keeps the body this far from the roadmap's wall (see
    :func:`_shield`) [0.0005 m; None: no filter].  extension_limit : the segments' extension
    bounds in the airway, +- this (see :func:`with_extension_limit`) [0.01 m; None: the robot's].
    min_lead : the insertion stage keeps the base this far behind the trail's end (see
    :class:`~cwbc.broncho.insertion.InsertionStage`) [None: the shortest the body can be, the rest
    length less ``extension_limit`` per segment, 120 mm on the default robot; half the rest length
    without an extension limit].  With half the rest length the stage could push the base to
    75 mm behind a tip that did not advance, and the 150 mm body folded into an S or a loop
    between them (seen at the turn from LMB into LUL).
    heading_length / heading_hold : after the insertion has been stuck and backed off, the retry
    aims the tip at the chosen lumen: during each back-off and for ``heading_hold`` seconds after
    it [15 s] the last ``heading_length`` of the shape reference is laid along the goal direction,
    ending at the tip reference (see :func:`_heading_reference`) [0.03 m; 0: never].  The plain
    follow-the-leader reference asks for almost no turn (it follows the current body, and the tip
    reference lies a few millimetres ahead along the tip's own tangent): in the sharp turn into
    the lingula the distal segment curled instead of turning, and every retry did the same (LB4
    failed on every seed).  Asking for the heading all the time is worse: from the main bronchus
    the tip turned toward the right upper lobe's opening before reaching it and stalled at its
    wall (RB1-RB3 failed on both seeds).
    trail_centring : the assisted mode records the tip's position for the trail (the path the
    base will follow) pulled up the roadmap wall's gradient until it has this much room (m), when
    it has less [0.003 m; 0: the tip's raw position].  The shaft follows the trail: where the tip
    passed close to the wall, the base later carried the proximal segment into the filter's
    margin and the insertion was held back (LB5, seed 0: stuck 15 mm short from 80 s on).
    plant : what the robot's body really does, the truth the metrics, the camera and the wall
    see (:class:`AirwayPlant`) ["nominal": the kinematic model, the controller's own model;
    "cosserat": the Cosserat rod of :class:`cwbc.plant.CosseratPlant` with the material and
    tendon coupling of ``spec.plant``, under ``gravity``].  gravity : in the phantom's frame
    (m/s^2) for the Cosserat plant [(0, -9.81, 0): the patient lies supine, -y is posterior].
    shape_feedback : the assisted mode measures the body's shape (shape sensing) and adds the
    offset between the measured and the modelled backbone to the model it predicts with (MPPI
    and safety filter; offset-free MPC's constant-disturbance estimate) [True; no effect with
    the nominal plant, whose offset is zero].
    contact_points_per_segment : sampling of the metrics [10].  log_frames : camera frames kept
    for the figure [8].
    """

    dt: float = 0.05
    time_limit: float = 100.0
    camera_period: float = 0.4
    lookahead: float = 0.04
    final_approach: float = 0.06
    max_selection_angle_deg: float = 50.0
    reach_fraction: float = 0.5
    clearance_extra: float = 0.001
    tip_lead: float = 0.008
    centre_clearance: float = 0.004
    goal_hold: float = 1.0
    goal_tau: float = 0.5
    rate_limit: float = 0.01
    distal_shape_scale: float = 10.0
    clearance_mode_extra: float = 0.0005
    wall_grid_spacing: float = 0.0015
    samples: int = 500
    horizon: int = 10
    camera_fov_deg: float = 100.0
    image_size: int = 128
    monocular: Mapping[str, Any] | None = None
    joystick: JoystickParams = JoystickParams()
    release: float = 5e-4
    max_penetration: float = 0.001
    shield_margin: float | None = 0.0005
    extension_limit: float | None = 0.01
    min_lead: float | None = None
    heading_length: float = 0.03
    heading_hold: float = 15.0
    trail_centring: float = 0.003
    plant: str = "nominal"
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    shape_feedback: bool = True
    contact_points_per_segment: int = 10
    log_frames: int = 8

    def __post_init__(self) -> None:
        for name in ("dt", "time_limit", "camera_period", "lookahead", "final_approach",
                     "reach_fraction", "camera_fov_deg", "wall_grid_spacing", "goal_hold", "goal_tau", "rate_limit"):
            object.__setattr__(self, name, check_number(getattr(self, name), name, strict=True))
        for name in ("clearance_extra", "release", "tip_lead", "max_penetration", "centre_clearance", "distal_shape_scale",
                     "clearance_mode_extra", "heading_length", "heading_hold", "trail_centring"):
            object.__setattr__(self, name, check_number(getattr(self, name), name))
        if self.shield_margin is not None:
            object.__setattr__(self, "shield_margin", check_number(self.shield_margin, "shield_margin"))
        if self.extension_limit is not None:
            object.__setattr__(self, "extension_limit", check_number(self.extension_limit, "extension_limit", strict=True))
        if self.min_lead is not None:
            object.__setattr__(self, "min_lead", check_number(self.min_lead, "min_lead"))
        a = check_number(self.max_selection_angle_deg, "max_selection_angle_deg", strict=True)
        if a > 180:
            raise ValueError(f"max_selection_angle_deg must be in (0, 180], got {a}")
        object.__setattr__(self, "max_selection_angle_deg", a)
        if self.camera_period < self.dt - 1e-12:
            raise ValueError(f"camera_period ({self.camera_period} s) must be >= dt ({self.dt} s)")
        object.__setattr__(self, "samples", check_int(self.samples, "samples", 2))
        object.__setattr__(self, "horizon", check_int(self.horizon, "horizon", 1))
        object.__setattr__(self, "image_size", check_int(self.image_size, "image_size", 16))
        object.__setattr__(self, "contact_points_per_segment", check_int(self.contact_points_per_segment, "contact_points_per_segment", 2))
        object.__setattr__(self, "log_frames", check_int(self.log_frames, "log_frames", 0))
        if not isinstance(self.joystick, JoystickParams):
            raise ValueError(f"joystick must be a JoystickParams, got {type(self.joystick).__name__}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        g = np.asarray(self.gravity, dtype=float) if not isinstance(self.gravity, str) else np.array([np.nan])
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2, phantom frame), got {self.gravity!r}")
        object.__setattr__(self, "gravity", tuple(float(x) for x in g))
        if not isinstance(self.shape_feedback, (bool, np.bool_)):
            raise ValueError(f"shape_feedback must be true or false, got {self.shape_feedback!r}")
        object.__setattr__(self, "shape_feedback", bool(self.shape_feedback))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["monocular"] = dict(self.monocular) if self.monocular else None
        return d


# ------------------------------------------------------------------------------ perception
@dataclass
class Observation:
    """One camera frame and what perception made of it."""

    t: float
    frame: Any  # cwbc.broncho.camera.DepthFrame (the true render)
    estimate: np.ndarray  # (H, W) monocular depth estimate (unknown scale)
    detections: list
    chosen: Any  # Detection or None
    goal_world: np.ndarray | None  # unit bearing of the chosen lumen, world frame
    desired_world: np.ndarray  # the operator's desired direction (route), world frame


class Perception:
    """Tip camera -> monocular depth -> lumen detections -> the operator's choice.

    airway, camera (:class:`~cwbc.broncho.camera.PinholeCamera`), depth model
    (:class:`~cwbc.broncho.camera.MonocularDepth`) and a detector with ``detect(image)``
    (:class:`~cwbc.broncho.lumen.LumenDetector`).
    """

    def __init__(self, airway: Airway, camera: Any, monocular: Any, detector: Any, seed: int,
                 max_selection_angle_deg: float = 50.0) -> None:
        self.airway = airway
        self.camera = camera
        self.depth_seq = monocular.sequence(seed)
        self.detector = detector
        self.max_angle = math.radians(max_selection_angle_deg)

    def observe(self, t: float, tip: np.ndarray, tip_R: np.ndarray, desired_world: np.ndarray,
                pixel_noise: tuple[np.random.Generator, float] | None = None) -> Observation:
        from .camera import camera_pose_from_tip, render_depth
        from .lumen import bearing

        pose = camera_pose_from_tip(tip, tip_R)
        frame = render_depth(self.airway, self.camera, pose)
        if not frame.inside:
            return Observation(t, frame, np.zeros_like(frame.depth), [], None, None, desired_world)
        est = self.depth_seq.estimate(frame)
        dets = list(self.detector.detect(est))
        K = self.camera.K
        best, best_cos, best_dir = None, -2.0, None
        for d in dets:
            b = np.asarray(bearing(d, K), dtype=float)
            if pixel_noise is not None:
                rng, sd = pixel_noise
                u, v = d.center
                u, v = u + sd * rng.standard_normal(), v + sd * rng.standard_normal()
                b = np.linalg.solve(K, np.array([u, v, 1.0]))
                b /= np.linalg.norm(b)
            w = pose.rotation @ b
            c = float(w @ desired_world)
            if c > best_cos:
                best, best_cos, best_dir = d, c, w
        if best is not None and best_cos < math.cos(self.max_angle):
            best, best_dir = None, None
        return Observation(t, frame, est, dets, best, best_dir, desired_world)


class RouteGuide:
    """The operator's knowledge of the route on the roadmap: which opening to take next.

    The tip is located on the route's centreline (projection, never jumping back more than 5 cm
    along it); the desired direction points from the tip to the far end of the *next* branch of
    the route (so at every bifurcation it names the correct side, however far the carina still
    is; a point just inside the next branch lies so close to the carina that, from a tip off the
    axis, the wrong opening can be the closer bearing), or to the target itself within ``final``
    of it or in the last branch.
    """

    def __init__(self, airway: Airway, target: str, final: float) -> None:
        t = airway.target(target)
        self.target = np.asarray(t.point, dtype=float)
        self.route = airway.path_to(t.branch)
        self.branches = [airway.branch(n) for n in self.route]
        self.final = float(final)
        pts, owner = [], []
        for i, b in enumerate(self.branches):
            p = b.points if i == 0 else b.points[1:]
            pts.append(p)
            owner += [i] * len(p)
        self.line = np.concatenate(pts)
        self.owner = np.array(owner)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.line, axis=0), axis=1))])
        self.s_hint = 0.0
        self.index = 0

    def locate(self, tip: np.ndarray) -> int:
        """Index (into the route) of the branch the tip is in, by projection on the centreline."""
        a, b = self.line[:-1], self.line[1:]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-18)
        w = np.clip(((tip - a) * ab).sum(1) / L2, 0.0, 1.0)
        dist = np.linalg.norm(a + w[:, None] * ab - tip, axis=1)
        s_proj = self.s[:-1] + w * np.sqrt(L2)
        dist = np.where(s_proj >= self.s_hint - 0.05, dist, np.inf)
        i = int(np.argmin(dist))
        self.s_hint = max(self.s_hint, float(s_proj[i]))
        self.index = max(self.index, int(self.owner[i + 1]))
        return self.index

    def desired(self, tip: np.ndarray) -> np.ndarray:
        """Unit desired direction (world) from the tip."""
        i = self.locate(tip)
        if i + 1 >= len(self.branches) or np.linalg.norm(self.target - tip) < self.final:
            goal = self.target
        else:  # the far end of the next branch: which opening leads where the route goes
            goal = self.branches[i + 1].points[-1]
        d = goal - tip
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-9 else self.branches[min(i + 1, len(self.branches) - 1)].direction


# ------------------------------------------------------------------------------ joystick
class JoystickOperator:
    """The human operator of the joystick-only mode (see :class:`JoystickParams`).

    Each camera frame gives a perceived offset of the chosen lumen from the image centre; the
    operator's deflection ``omega = steer_gain * offset`` (bending rate about the camera's x / y
    axes, rad/s) reaches the joystick ``reaction_delay`` later, through a first-order low-pass of
    ``bandwidth_hz``, with signal-dependent motor noise.  :meth:`command` returns the bending
    rate and the insertion speed for this control step.
    """

    def __init__(self, params: JoystickParams, dt: float, rng: np.random.Generator) -> None:
        self.p = params
        self.dt = float(dt)
        self.rng = rng
        n = max(0, int(round(params.reaction_delay / self.dt)))
        self._queue: deque = deque([(np.zeros(2), 0.0)] * n)
        self._lat = np.zeros(2)
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * params.bandwidth_hz * self.dt)
        self._intent = (np.zeros(2), 0.0)
        self._retract_left = 0.0
        self._stuck = 0.0
        self._attempts = 0
        self._progress = 0.0
        self._t = 0.0

    def perceive(self, obs: Observation) -> None:
        """Update the operator's intent from a camera frame."""
        p = self.p
        frame = obs.frame
        if not frame.inside:
            self._retract_left = p.retract_time
            self._intent = (np.zeros(2), 0.0)
            return
        if not obs.detections:  # "red-out": no opening in view, the wall fills the image
            self._retract_left = p.retract_time
        if obs.goal_world is None:
            self._intent = (np.zeros(2), p.slow_fraction * p.v_max)
            return
        g = frame.pose.rotation.T @ obs.goal_world  # camera frame
        off = np.array([math.atan2(g[0], g[2]), math.atan2(g[1], g[2])])
        # the wall that looks close (the nearest tenth of the image, much nearer than the
        # frame's median) pushes the aim away from it: lumen centring as a human does it
        est = obs.estimate
        near = est <= np.quantile(est, 0.1)
        if float(np.median(est[near])) < p.near_wall_ratio * float(np.median(est)):
            K = frame.camera.K
            vv, uu = np.nonzero(near)
            wall_off = np.array([math.atan((uu.mean() - K[0, 2]) / K[0, 0]), math.atan((vv.mean() - K[1, 2]) / K[1, 1])])
            off = off - p.wall_gain * wall_off
        ang = math.degrees(math.acos(max(-1.0, min(1.0, g[2]))))
        f = 1.0 if ang <= p.centred_deg else (
            p.slow_fraction if ang >= p.off_deg else
            1.0 - (1.0 - p.slow_fraction) * (ang - p.centred_deg) / (p.off_deg - p.centred_deg))
        self._intent = (p.steer_gain * off, f * p.v_max)  # (tangent rate about camera x/y, rad/s; m/s)

    def feedback(self, commanded: float, moved: float) -> None:
        """What the operator sees of the insertion: pushing without moving for ``stuck_time``
        (the view does not change, the shaft resists) makes them pull back."""
        if commanded > 0 and moved < 0.25 * commanded:
            self._stuck += self.dt
        else:
            self._stuck = 0.0
        if self._stuck >= self.p.stuck_time and self._retract_left <= 0:
            # each further attempt that sticks pulls back farther (up to 4x) before the next try
            self._attempts = min(self._attempts + 1, 4)
            self._retract_left = self.p.retract_time * self._attempts
            self._stuck = 0.0
        elif moved > 0 and self._retract_left <= 0 and self._stuck == 0.0:
            self._progress += moved
            if self._progress > 0.02:  # 2 cm of progress: the obstacle is behind
                self._attempts, self._progress = 0, 0.0

    def command(self) -> tuple[np.ndarray, float]:
        p = self.p
        self._t += self.dt
        self._queue.append((self._intent[0].copy(), self._intent[1]))
        lat, v = self._queue.popleft()
        self._lat += self._alpha * (lat - self._lat)
        noise = self.rng.standard_normal(2) * (p.motor_noise * np.abs(self._lat) + p.motor_noise_floor)
        out = self._lat + noise
        if self._retract_left > 0:
            self._retract_left -= self.dt
            return out, -p.retract_speed
        return out, v


# ------------------------------------------------------------------------------- a trial
@dataclass
class TargetResult:
    """One trial's record (the summary entry) and its log."""

    record: dict[str, Any]
    log: dict[str, np.ndarray]
    frames: list[dict[str, Any]] = field(default_factory=list)


def _curve_at(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = np.clip(s, 0.0, S[-1])
    return np.stack([np.interp(s, S, points[:, k]) for k in range(3)], axis=-1)


def _heading_reference(shape_w: np.ndarray, tip_w: np.ndarray, s_ref: np.ndarray, goal: np.ndarray,
                       length: float) -> np.ndarray:
    """The shape reference with its distal part turned toward the goal direction.

    shape_w (T, m, 3) the reference points of each horizon step (world), tip_w (T, 3) the tip
    references, s_ref (m,) the points' arc lengths along the reference, goal (3,) a unit direction.
    A point ``ds = s_ref[-1] - s_ref[i]`` behind the tip is moved toward the straight line through
    the tip reference along ``goal`` (the point ``tip_w - ds goal``), with weight
    ``1 - ds / length`` (0 beyond ``length``): the reference ends at the tip reference, pointing
    along ``goal``.  ``length`` 0 returns ``shape_w`` unchanged.  Returns (T, m, 3)."""
    if length <= 0:
        return shape_w
    ds = s_ref[-1] - s_ref  # (m,)
    w = np.clip(1.0 - ds / length, 0.0, 1.0)[None, :, None]
    line = tip_w[:, None, :] - ds[None, :, None] * np.asarray(goal, dtype=float)[None, None, :]
    return (1.0 - w) * shape_w + w * line


def _follow_reference(stage: InsertionStage, x_b: np.ndarray, path: np.ndarray, s_ref: np.ndarray,
                      steps: np.ndarray) -> np.ndarray:
    """The follow-the-leader shape reference of each horizon step, world ``(T, m, 3)``.

    The curve "trail behind the base, base, current body (``x_b (m, 3)``, base frame), planned
    ``path (n, 3)`` from the tip" is sampled at the arc lengths ``s_ref (m,)`` (from the base)
    slid by each step's insertion ``steps (T,)`` (m): forward, the body moves on into the path;
    backing off (negative steps), it slides back along its own path onto the trail it came
    along, so that a retreat asks for no new shape.  (Without the trail behind the base the
    reference stayed where the body was while the base pulled back: every retreat the safety
    filter checked pressed the body toward the wall it was stuck at, and it was refused.)"""
    tail = stage.trail_behind(0.005 - float(steps.min())) if float(steps.min()) < 0 else np.zeros((0, 3))
    curve = np.concatenate([tail, stage.p[None], stage.to_world(x_b), path[1:]])
    behind = float(np.linalg.norm(np.diff(curve[:len(tail) + 1], axis=0), axis=1).sum())
    return _curve_at(curve, behind + s_ref[None, :] + np.maximum(steps, -behind)[:, None])


def _arc_lengths(x: np.ndarray) -> np.ndarray:
    """Arc length from the base (origin of the base frame) to each backbone point (m,)."""
    pts = np.concatenate([np.zeros((1, 3)), x])
    return np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))


def navigate_target(airway: Airway, spec: RobotSpec, target: str, mode: str = "assisted", task: str = "balanced",
                    config: NavigationConfig | None = None, seed: int = 0, detector: Any = None,
                    keep_frames: bool = False, model: Any = None) -> TargetResult:
    """Drive the robot from the trachea entrance to ``target``; see the module docstring.

    detector : a :class:`~cwbc.broncho.lumen.LumenDetector` (default the classical one).
    keep_frames : keep up to ``config.log_frames`` camera frames (for figures).
    model : the assisted controller's model of the robot (MPPI and safety filter): None, the
        kinematic model; or a learned model such as :class:`cwbc.learn.HybridModel` (trained on
        the plant, e.g. ``cwbc train-residual``) or a path to its folder.  With
        ``shape_feedback`` it is corrected by the measured shape's offset like the kinematic model.
    """
    from ..control import CostWeights, JacobianPD, MPPI, MPPIConfig, ModeSettings, ManagedController, PDConfig, TaskManager
    from .camera import MonocularDepth, PinholeCamera
    from .lumen import ClassicalLumenDetector, plan_path

    cfg = NavigationConfig() if config is None else config
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    spec = with_extension_limit(spec, cfg.extension_limit)
    tgt = airway.target(target)
    ss = np.random.SeedSequence([int(seed), TARGET_INDEX.get(target, 99)])
    s_ctrl, s_cam, s_op = (int(c.generate_state(1)[0]) for c in ss.spawn(3))
    rng_op = np.random.default_rng(s_op)

    body_r = float(spec.plant.rod_radius)
    route = airway.path_to(tgt.branch)
    guide = RouteGuide(airway, target, cfg.final_approach)
    end_r = float(airway.branch(tgt.branch).radius[-1])
    reach_r = cfg.reach_fraction * end_r

    stage = InsertionStage(spec, min_lead=_min_lead(spec, cfg))
    plant = AirwayPlant(spec, cfg.plant, cfg.gravity)  # the truth; the controller has its own model
    q = spec.zero()
    if isinstance(model, (str, os.PathLike)):
        from ..sim.runner import _load_model

        model = _load_model(str(model))
    # shape sensing: the measured body's offset from the model corrects the controller's model
    feedback = cfg.shape_feedback and not (plant.is_model and model is None)
    corrected = ShapeCorrectedModel(spec, model) if (feedback or model is not None) else None
    monitor = ContactMonitor(airway, body_r, release=cfg.release)
    camera = PinholeCamera(width=cfg.image_size, height=cfg.image_size, fov_deg=cfg.camera_fov_deg)
    mono = MonocularDepth(**dict(cfg.monocular or {}))
    perception = Perception(airway, camera, mono, detector or ClassicalLumenDetector(), s_cam, cfg.max_selection_angle_deg)

    wall = airway.sdf_grid(route, spacing=cfg.wall_grid_spacing)  # the roadmap's wall along the route
    T = cfg.horizon
    if mode == "assisted":
        ts = TASK_SETTINGS[task]
        weights = CostWeights(clearance=body_r + cfg.clearance_extra,
                              segment_shape_scale=tuple([1.0] * (spec.n_segments - 1) + [cfg.distal_shape_scale]))
        mppi = MPPI(spec, MPPIConfig(samples=cfg.samples, horizon=T, dt=cfg.dt, seed=s_ctrl), weights, model=corrected)
        settings = ModeSettings(clearance_extra=cfg.clearance_mode_extra, rate_limit=cfg.rate_limit,
                                **dict(ts.get("manager", {})))
        manager = TaskManager(spec, weights, settings, dt=cfg.dt, modes=ts["modes"])
        ctrl: Any = ManagedController(mppi, manager)
        policy: InsertionPolicy = ts["insertion"]
        shield = None if cfg.shield_margin is None else cfg.shield_margin + float(ts.get("shield_extra", 0.0))
        operator = None
    else:
        ctrl = JacobianPD(spec, PDConfig(dt=cfg.dt, horizon=T, kp=0.8 / cfg.dt))  # 80 % of the error per step
        operator = JoystickOperator(cfg.joystick, cfg.dt, rng_op)
        nseg = spec.n_segments
        mobility = cfg.joystick.proximal_mobility ** np.arange(nseg - 1, -1, -1.0)  # base ... tip = 1
        policy = None

    pps_c = cfg.contact_points_per_segment
    n_steps = int(round(cfg.time_limit / cfg.dt))
    cam_every = max(1, int(round(cfg.camera_period / cfg.dt)))
    # speed: the insertion the stage made (m/s); speed_request: what the policy (assisted,
    # negative while backing off) or the operator (joystick) asked for, before the safety filter
    # and the wall: where they differ, the step was held back
    log: dict[str, list] = {k: [] for k in ("t", "q", "base", "backbone", "clearance", "in_contact", "speed",
                                            "speed_request", "goal", "tip")}
    frames: list[dict[str, Any]] = []
    goal = stage.direction.copy()
    reached = False
    stuck = backing = t_seen = heading_until = 0.0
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
        c = monitor.update(X)
        p_b, R_b = stage.pose()
        Tb = np.eye(4)
        Tb[:3, :3], Tb[:3, 3] = R_b, p_b
        log["t"].append(t)
        log["q"].append(q.copy())
        log["base"].append(Tb)
        log["backbone"].append(X)
        log["clearance"].append(c)
        log["in_contact"].append(monitor.in_contact)
        log["tip"].append(tip)
        if np.linalg.norm(tip - tgt.point) <= reach_r and airway.signed_distance(tip) > 0:
            reached = True
            log["speed"].append(0.0)
            log["speed_request"].append(0.0)
            log["goal"].append(goal.copy())
            break
        if k == n_steps:
            log["speed"].append(0.0)
            log["speed_request"].append(0.0)
            log["goal"].append(goal.copy())
            break

        # perception at the camera rate
        if k % cam_every == 0:
            desired = guide.desired(tip)
            noise = (rng_op, cfg.joystick.perception_noise_px) if mode == "joystick" else None
            obs = perception.observe(t, tip, tip_R, desired, pixel_noise=noise)
            # the chosen lumen's bearing; with no opening in view toward the route the previous
            # goal is kept for ``goal_hold`` s (the roadmap's straight line to the next branch
            # cuts corners), then the roadmap's direction is used until an opening is seen again
            new_goal = None
            if obs.goal_world is not None:
                new_goal, t_seen = obs.goal_world, t
            elif t - t_seen > cfg.goal_hold:
                new_goal = desired
            if new_goal is not None:  # low-pass (time constant goal_tau): one noisy frame does not swing the tip
                a = 1.0 - math.exp(-cfg.camera_period / cfg.goal_tau) if mode == "assisted" else 1.0
                goal = (1.0 - a) * goal + a * new_goal
                goal /= np.linalg.norm(goal)
            if operator is not None:
                operator.perceive(obs)
            if keep_frames and len(frames) < cfg.log_frames:
                here = _branch_at(airway, tip, route)
                if here != last_chosen_branch or k == 0:
                    frames.append({"t": t, "branch": here, "intensity": obs.frame.intensity, "estimate": obs.estimate,
                                   "detections": obs.detections, "chosen": obs.chosen})
                    last_chosen_branch = here

        if mode == "assisted":
            x_b = plant.backbone(q, mppi.pps, stage.R)  # the body's shape (measured)
            if feedback:
                corrected.measure(q, x_b, mppi.pps)
            tip_t = tip_R[:, 2]
            v = policy.speed(float(wall(X).min()) - body_r, float(tip_t @ goal))
            if backing > 0:  # backing off after being stuck
                backing -= cfg.dt
                v = -policy.back_off_speed
            s_i = _arc_lengths(x_b)
            # where the base will be at each step of the horizon (it moves along the trail)
            steps = (np.arange(1, T + 1) * cfg.dt) * v
            P_t, R_t = stage.predict(steps)
            # follow the leader: the desired body lies along "current body, then the planned path",
            # at the rest length plus the tip lead, slid forward by the insertion over the horizon;
            # the path is long enough for that even when the body is shorter than its rest length
            # (a curve cut short would let the body shrink: the trail then stops growing)
            L_ref = spec.rest_length + cfg.tip_lead
            reach = max(cfg.lookahead, L_ref + max(float(steps.max()), 0.0) - float(s_i[-1]) + 0.005)
            path = plan_path(tip, tip_t, goal, reach, n=max(20, int(math.ceil(20 * reach / cfg.lookahead))))
            s_ref = s_i * (L_ref / s_i[-1])
            shape_w = _follow_reference(stage, x_b, path, s_ref, steps)  # (T, m, 3)
            tip_w = shape_w[:, -1, :]
            # centring: a tip with less than ``centre_clearance`` of room is pulled up the wall
            # distance's gradient (the roadmap's), by the missing room
            tip_w = tip_w + _centring(wall, tip, body_r, cfg.centre_clearance)
            # retrying after a back-off: the distal part of the reference points along the goal
            if t < heading_until:
                shape_w = _heading_reference(shape_w, tip_w, s_ref, goal, cfg.heading_length)
            shape_ref = np.einsum("tmj,tjk->tmk", shape_w - P_t[:, None, :], R_t)  # each step's base frame
            tip_ref = np.einsum("tj,tjk->tk", tip_w - P_t, R_t)
            q_cmd = ctrl.step(q, tip_ref, shape_ref=shape_ref, obstacles=MovingWall(wall, P_t, R_t))
            v_req = v  # what the policy asked for: the filter holding it back is being stuck too
            if shield is not None:
                q_cmd, v = _shield(stage, wall, spec, q, spec.clip(q_cmd), v, cfg.dt, body_r, shield, mppi.pps,
                                   repair=cfg.rate_limit * cfg.dt, body=corrected)
        else:
            omega, v = operator.command()
            # the joystick bends the tip: a tangent rate about the camera's x / y axes, resolved
            # over all segments by damped least squares on the tip-tangent Jacobian (no shape,
            # no wall: no whole-body awareness)
            t_b = R_b.T @ tip_R[:, 2]
            turn = R_b.T @ (tip_R[:, 0] * omega[0] + tip_R[:, 1] * omega[1]) * cfg.dt
            t_des = t_b + turn
            t_des /= np.linalg.norm(t_des)
            Jt = _tangent_jacobian(spec, q)
            Wi = np.repeat(mobility, 3)  # a bronchoscope's bending section: mostly the distal segment
            G = (Jt * Wi) @ Jt.T + cfg.joystick.damping**2 * np.eye(3)
            dq = Wi * (Jt.T @ np.linalg.solve(G, t_des - t_b))
            q_cmd = q + np.clip(dq, -cfg.joystick.max_step, cfg.joystick.max_step)
        q_new, adv = _wall_blocks(stage, monitor, spec, q, spec.clip(q_cmd), v * cfg.dt, c, cfg.max_penetration,
                                  pps_c, plant)
        if operator is not None:
            operator.feedback(v * cfg.dt, adv)
        elif v_req > 0 and adv < 0.25 * v_req * cfg.dt:
            stuck += cfg.dt  # the insertion could not move (wall, filter, or a tip that does not lead)
            if stuck >= policy.stuck_time:
                backing, stuck = policy.back_off_time, 0.0
                heading_until = t + policy.back_off_time + cfg.heading_hold  # the retry aims the tip
        else:
            stuck = 0.0
        log["speed"].append(adv / cfg.dt)
        log["speed_request"].append(v_req if operator is None else v)
        log["goal"].append(goal.copy())
        q = plant.apply(q_new)
        Xn, Rn = stage.backbone_world(q, 1, frames=True) if plant.is_model else plant.body_world(stage, q, pps_c, True)
        tip_rec = Xn[-1]
        if mode == "assisted" and cfg.trail_centring > 0:  # the shaft's path keeps some room
            tip_rec = tip_rec + _centring(wall, tip_rec, body_r, cfg.trail_centring)
        stage.record_tip(tip_rec, Rn[-1][:, 2])

    rec = {
        "name": target,
        "reached": bool(reached),
        "wall_contacts": int(monitor.contacts),
        "time_s": float(t),
        "path_length_m": float(tip_path),
        "min_clearance_m": float(monitor.min_clearance),
        "final_tip_error_m": float(np.linalg.norm(log["tip"][-1] - tgt.point)),
        "steps": len(log["t"]),
        "wall_time_s": time.perf_counter() - wall_t,
        "route": route,
    }
    arrays = {k: np.asarray(v) for k, v in log.items()}
    arrays["body_radius"] = np.asarray(body_r)
    arrays["target_point"] = np.asarray(tgt.point)
    return TargetResult(rec, arrays, frames)


class MovingWall(_SDFObstacle):
    """The roadmap's wall seen from the robot's base at each step of the MPPI horizon.

    MPPI predicts the backbone in the base frame; the base moves along the trail over the
    horizon, so the points of step t are placed in the world with that step's base pose
    ``(P[t], R[t])`` before the wall distance is looked up.  ``batch_shape = (T,)`` like a
    moving obstacle set: the linear-rollout cost hands over points with the horizon as the
    leading axis, ``(T, ..., 3)``; any other shape is placed with the first pose.
    """

    def __init__(self, fn: Any, P: np.ndarray, R: np.ndarray) -> None:
        super().__init__(fn, name="airway wall (route roadmap, moving base frame)")
        self.P, self.R = P, R
        self.batch_shape = (P.shape[0],)

    def _signed_distance(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        T = self.P.shape[0]
        if p.ndim >= 2 and p.shape[0] == T:
            flat = p.reshape(T, -1, 3)
            w = self.P[:, None, :] + np.einsum("tnj,tij->tni", flat, self.R)
        else:
            w = self.P[0] + p.reshape(-1, 3) @ self.R[0].T
        return np.asarray(self.fn(w)).reshape(p.shape[:-1])


class AirwayPlant:
    """The robot's body in the airway as the plant makes it: the truth that the metrics, the
    camera, the wall and the shape sensing see (the controller's model may differ from it).

    spec : RobotSpec; kind : "nominal" (the kinematic model) or "cosserat"
    (:class:`cwbc.plant.CosseratPlant`: material, tendon coupling and loads from ``spec.plant``);
    gravity : (3,) m/s^2 in the phantom's frame, turned into the base frame at every call (the
    base turns as it moves along the trail; the Cosserat plant only).

    The actuation follows the command exactly (:meth:`apply`).  :meth:`backbone` is the static
    equilibrium in the base frame, :meth:`body_world` the same in the phantom's frame with the
    frames: the Cosserat solver gives points only, so the tip frame is the model's turned
    (minimal rotation) onto the plant's tip tangent, taken from the last three points by a
    second-order one-sided difference (error ~ (kappa ds)^2 / 3, 3 mRad at 20 1/m and 5 mm).
    """

    def __init__(self, spec: RobotSpec, kind: str = "nominal", gravity: Any = (0.0, -9.81, 0.0)) -> None:
        if kind not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {kind!r}")
        self.spec = spec
        self.kind = kind
        self.gravity = np.asarray(gravity, dtype=float)
        if self.gravity.shape != (3,) or not np.all(np.isfinite(self.gravity)):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2), got {gravity!r}")
        if kind == "cosserat":
            from ..plant import CosseratPlant

            self._rod: Any = CosseratPlant(spec)
        else:
            self._rod = None
        self._memo: dict[Any, np.ndarray] = {}

    @property
    def is_model(self) -> bool:
        """True when the plant is the controller's own kinematic model."""
        return self._rod is None

    def apply(self, q_cmd: Any) -> np.ndarray:
        """The actuation the robot takes for the command (exactly the command)."""
        return self.spec.check(q_cmd, "q_cmd").astype(float).copy()

    def backbone(self, q: Any, pps: int, R_base: np.ndarray) -> np.ndarray:
        """Backbone points ``(m, 3)`` in the base frame for one actuation ``q (nq,)``, with the base
        turned by ``R_base`` (world_from_base) against gravity."""
        q = np.asarray(q, dtype=float)
        if self._rod is None:
            return model_backbone(self.spec, q, pps)
        key = (q.tobytes(), np.asarray(R_base, dtype=float).tobytes(), int(pps))
        x = self._memo.get(key)
        if x is None:
            self._rod.set_load(gravity=np.asarray(R_base).T @ self.gravity)
            x = self._rod.equilibrium(q, pps)
            if len(self._memo) > 64:
                self._memo.clear()
            self._memo[key] = x
        return x.copy()

    def body_world(self, stage: InsertionStage, q: Any, pps: int, frames: bool = False):
        """The body at ``q`` with the stage's base pose, in the phantom's frame ``(m, 3)`` (and
        rotations ``(m, 3, 3)``, world_from_point, when ``frames``)."""
        if self._rod is None:
            return stage.backbone_world(q, pps, frames=frames)
        x = self.backbone(q, pps, stage.R)
        if not frames:
            return stage.to_world(x)
        from .insertion import transport_frame

        _, Rm = model_backbone(self.spec, q, pps, frames=True)
        t = 3.0 * x[-1] - 4.0 * x[-2] + x[-3]
        Rm = Rm.copy()
        Rm[-1] = transport_frame(Rm[-1], t / np.linalg.norm(t))
        return stage.to_world(x), np.einsum("ij,mjk->mik", stage.R, Rm)


class ShapeCorrectedModel:
    """A backbone model plus the offset of the measured backbone from it: offset-free MPC's
    constant-disturbance estimate, with the body's shape measured (shape sensing).

    spec : the robot (its limits are the ones MPPI checks); base : the model corrected, an object
    with ``backbone(q (..., nq), points_per_segment)`` of the same geometry (segment lengths and
    tendon distances), e.g. a learned :class:`cwbc.learn.HybridModel` [None: the kinematic model].
    :meth:`measure` stores ``x_measured - base(q)`` per sampling; :meth:`backbone` adds it to the
    base model at any actuation (the Jacobian is the base model's).  A drop-in ``model`` for
    :class:`cwbc.control.MPPI` and the body model of the safety filter."""

    def __init__(self, spec: RobotSpec, base: Any = None) -> None:
        self.spec = spec
        if base is not None:
            if not callable(getattr(base, "backbone", None)):
                raise ValueError("base model must have a backbone(q, points_per_segment) method (e.g. cwbc.learn.HybridModel)")
            bspec = getattr(base, "spec", None)
            if bspec is not None:
                got = [(g.l0, g.d) for g in bspec.segments]
                want = [(g.l0, g.d) for g in spec.segments]
                if got != want:
                    raise ValueError(f"the learned model describes another robot: segments (l0, d) {got}, "
                                     f"the navigated robot has {want}")
        self.base = base
        self.offset: dict[int, np.ndarray] = {}

    def _base(self, q: Any, pps: int) -> np.ndarray:
        if self.base is None:
            return model_backbone(self.spec, q, pps)
        return np.asarray(self.base.backbone(np.asarray(q, dtype=float), pps), dtype=float)

    def measure(self, q: Any, x_measured: Any, pps: int) -> None:
        x = np.asarray(x_measured, dtype=float)
        m = self.spec.n_segments * int(pps)
        if x.shape != (m, 3) or not np.all(np.isfinite(x)):
            raise ValueError(f"measured backbone must be ({m}, 3) finite points for {pps} points per segment, "
                             f"got shape {x.shape}")
        self.offset[int(pps)] = x - self._base(q, int(pps))

    def backbone(self, q: Any, points_per_segment: int) -> np.ndarray:
        x = self._base(q, points_per_segment)
        d = self.offset.get(int(points_per_segment))
        return x if d is None else x + d


def _min_lead(spec: RobotSpec, cfg: NavigationConfig) -> float:
    """How far the insertion stage keeps the base behind the trail's end (m): ``cfg.min_lead``,
    or by default the shortest the body can be (the rest length less ``extension_limit`` per
    segment; half the rest length without a limit)."""
    if cfg.min_lead is not None:
        return cfg.min_lead
    if cfg.extension_limit is None:
        return 0.5 * spec.rest_length
    return max(0.0, spec.rest_length - spec.n_segments * cfg.extension_limit)


def _grad(fn: Any, p: np.ndarray, h: float = 5e-4) -> np.ndarray:
    """Unit gradient of a scalar field at ``p`` (central differences; zero vector if flat)."""
    P = p + h * np.concatenate([np.eye(3), -np.eye(3)])
    v = np.asarray(fn(P), dtype=float)
    g = (v[:3] - v[3:]) / (2 * h)
    n = float(np.linalg.norm(g))
    return g / n if n > 1e-12 else np.zeros(3)


def _centring(wall: Any, p: np.ndarray, body_r: float, room: float) -> np.ndarray:
    """The offset (3,) that gives a point with less than ``room`` of body clearance from the
    roadmap's wall ``wall`` that much room, to first order: up the wall distance's gradient by
    the missing room (zero when the point has the room)."""
    c = float(wall(p)) - body_r
    if c >= room:
        return np.zeros(3)
    return (room - c) * _grad(wall, p)


def _tangent_jacobian(spec: RobotSpec, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d(tip tangent, base frame)/dq (3, nq) by central differences (one batch of 2 nq tips)."""
    nq = spec.nq
    Q = np.repeat(q[None], 2 * nq, axis=0)
    Q[np.arange(nq), np.arange(nq)] += h
    Q[nq + np.arange(nq), np.arange(nq)] -= h
    _, R = model_backbone(spec, Q, 1, frames=True)
    t = R[:, -1, :, 2]
    return ((t[:nq] - t[nq:]) / (2 * h)).T


def with_extension_limit(spec: RobotSpec, limit: float | None) -> RobotSpec:
    """``spec`` with every segment's extension bounds narrowed to ``[-limit, limit]`` (m; None:
    unchanged).  In the airway the insertion stage keeps the base ``min_lead`` behind the trail's
    end; a body shortened below that by its extensions stops drawing the trail and the insertion
    deadlocks (measured: dL at -30 mm on LB6 and LB10), so navigation drives the robot with little
    extension."""
    if limit is None:
        return spec
    segs = tuple(dataclasses.replace(g, dl_limits=(max(g.dl_limits[0], -limit), min(g.dl_limits[1], limit)))
                 for g in spec.segments)
    return dataclasses.replace(spec, segments=segs)


def _shield(stage: InsertionStage, wall: Any, spec: RobotSpec, q: np.ndarray, q_cmd: np.ndarray, v: float,
            dt: float, body_r: float, margin: float, pps: int, repair: float | None = None,
            body: Any = None) -> tuple[np.ndarray, float]:
    """The assisted mode's safety filter on the MPPI's output: the step with the most progress
    -- of the commanded actuation change scaled by 1, 1/2, 1/4, 0 and the insertion by 1, 1/2,
    0 -- that keeps the body ``margin`` from the roadmap's wall, or at least does not bring it
    closer than it is now.  Uses only what the controller knows (the roadmap's wall ``wall``,
    the kinematic model, or ``body``: a model with ``backbone(Q, pps)`` such as
    :class:`ShapeCorrectedModel`), like the MPPI itself; returns (actuation, insertion speed).

    repair : when only standing still passes (every fraction of the command brings a body that
    is already within ``margin`` closer), step the actuation up the gradient of the body's
    (soft) smallest clearance instead, by at most ``repair`` per entry (m), if that gives it more
    room (see :func:`_clearance_gradient`).  Without it the body freezes there: the MPPI keeps
    sampling commands toward the goal, each of which the filter holds back (measured: LB4, LB5,
    LB6 stood still from 60-75 s until the time limit).  Backing off (``v < 0``) with every
    retreat coming closer, it first (before any step without insertion) tries the retreat with
    the most clearance, its actuation moved by up to four Gauss-Newton steps on the clearance at
    the retreated base pose (each entry at most ``repair`` from ``q``, or as far as the
    command), and sends it if that keeps the body where a plain step must.  Constant-curvature
    segments cannot slide exactly along their own curve, so a retreat of a body wedged at the
    margin came out 0.2-0.4 mm closer, and every one was refused (LB4 of
    randomized phantom 2: from 58 s to the time limit)."""
    fa = np.array([1.0, 0.5, 0.25, 0.0])
    fv = np.array([1.0, 0.5, 0.0]) if v > 0 else np.array([1.0, 0.0])
    A, V = np.meshgrid(fa, fv)  # rows: insertion fraction; within a row, the actuation fraction
    A, V = A.ravel(), V.ravel()
    Q = q + A[:, None] * (q_cmd - q)[None]
    c = _roadmap_clearances(stage, wall, spec, Q, V * v * dt, body_r, pps, body).min(axis=1)
    c_now = c[-1]  # nothing changed (actuation 0, insertion 0)
    need = min(margin, c_now)
    ok = c >= need
    i = int(np.argmax(ok))  # the first: most insertion, then most actuation change
    if repair is not None and v < 0 and not ok[V > 0].any():
        # backing off, and every retreat comes closer: the segments cannot slide exactly along
        # their own curve.  Take the best retreat and move its actuation by Gauss-Newton steps
        # on the clearance at the retreated base pose (with a halving line search), at most
        # ``repair`` per entry from the current actuation (or as far as the command), until it
        # keeps ``need``.
        j = int(np.argmax(np.where(V > 0, c, -np.inf)))
        qr, cr = Q[j], float(c[j])
        lo, hi = np.minimum(q - repair, qr), np.maximum(q + repair, qr)
        for _ in range(4):
            g = _clearance_gradient(stage, wall, spec, qr, body_r, pps, body=body, advance=v * dt)
            gg = float(g @ g)
            if gg <= 0:
                break
            step = (need - cr + 1e-5) / gg * g
            Qn = spec.clip(np.clip(qr + np.array([1.0, 0.5, 0.25])[:, None] * step[None], lo, hi))
            cn = _roadmap_clearances(stage, wall, spec, Qn, np.full(3, v * dt), body_r, pps, body).min(axis=1)
            b = int(np.argmax(cn))
            if cn[b] <= cr:
                break
            qr, cr = Qn[b], float(cn[b])
            if cr >= need:
                return qr, float(v)
    if repair is not None and i == len(ok) - 1 and c_now < margin:
        g = _clearance_gradient(stage, wall, spec, q, body_r, pps, body=body)
        gmax = float(np.abs(g).max())
        if gmax > 0:
            Qr = spec.clip(q + np.array([1.0, 0.5, 0.25])[:, None] * (repair / gmax) * g[None])
            cr = _roadmap_clearances(stage, wall, spec, Qr, np.zeros(3), body_r, pps, body).min(axis=1)
            better = cr > c_now
            if better.any():
                return Qr[int(np.argmax(better))], 0.0
    return Q[i], float(V[i] * v)


def _roadmap_clearances(stage: InsertionStage, wall: Any, spec: RobotSpec, Q: np.ndarray, advances: np.ndarray,
                        body_r: float, pps: int, body: Any = None) -> np.ndarray:
    """Clearance (m) of the body surface from the roadmap's wall at each backbone point, for
    actuations ``Q (n, nq)`` with the base advanced by ``advances (n,)`` m: ``(n, m)``.  The body
    is the kinematic model's, or ``body.backbone(Q, pps)``."""
    P, R = stage.predict(advances)
    x = model_backbone(spec, Q, pps) if body is None else body.backbone(Q, pps)
    X = P[:, None, :] + np.einsum("nmj,nij->nmi", x, R)
    return np.asarray(wall(X.reshape(-1, 3))).reshape(X.shape[:2]) - body_r


def _clearance_gradient(stage: InsertionStage, wall: Any, spec: RobotSpec, q: np.ndarray, body_r: float, pps: int,
                        h: float = 1e-4, tau: float = 3e-4, body: Any = None, advance: float = 0.0) -> np.ndarray:
    """Gradient over the actuation (central differences, step ``h`` m) of the body's soft
    smallest clearance from the roadmap's wall, ``-tau log sum exp(-c_j / tau)`` over the
    backbone points (tau 0.3 mm: the points within about a millimetre of the closest count),
    with the base advanced by ``advance`` m along the trail (negative: backed off)."""
    nq = spec.nq
    E = h * np.eye(nq)
    Q = spec.clip(np.concatenate([q + E, q - E]))
    step = (Q[:nq] - Q[nq:]).diagonal()
    c = _roadmap_clearances(stage, wall, spec, Q, np.full(2 * nq, float(advance)), body_r, pps, body)
    lo = c.min(axis=1, keepdims=True)
    soft = lo[:, 0] - tau * np.log(np.exp(-(c - lo) / tau).sum(axis=1))
    return np.where(step > 0, (soft[:nq] - soft[nq:]) / np.where(step > 0, step, 1.0), 0.0)


def _wall_blocks(stage: InsertionStage, monitor: ContactMonitor, spec: RobotSpec, q: np.ndarray, q_cmd: np.ndarray,
                 advance: float, c_now: float, max_penetration: float, pps: int,
                 plant: AirwayPlant | None = None) -> tuple[np.ndarray, float]:
    """The wall stops the robot: a step (actuation change and insertion) that would push the body
    (the plant's, :class:`AirwayPlant`; default the kinematic model) more than ``max_penetration``
    into the wall, and deeper than it is now, is not taken; the insertion alone, then the
    actuation change alone, are tried instead.  Advances the stage by what is taken; returns
    (actuation, insertion distance)."""
    floor = min(-max_penetration, c_now)

    def ok(qq: np.ndarray) -> bool:
        X = stage.backbone_world(qq, pps) if plant is None else plant.body_world(stage, qq, pps)
        return float(monitor.clearance(X).min()) >= floor

    saved = (stage.s_base, stage.p.copy(), stage.R.copy(), stage.inserted)
    moved = stage.advance(advance)
    if ok(q_cmd):
        return q_cmd, moved
    if ok(q):
        return q.copy(), moved
    stage.s_base, stage.p, stage.R, stage.inserted = saved
    if ok(q_cmd):
        return q_cmd, 0.0
    return q.copy(), 0.0


def _branch_at(airway: Airway, p: np.ndarray, names: Sequence[str]) -> str:
    """The branch of ``names`` whose lumen holds ``p`` deepest."""
    best, bd = names[0], -np.inf
    for n in names:
        d = float(airway.signed_distance(p, branches=[n]))
        if d > bd:
            best, bd = n, d
    return best


TARGET_INDEX = {n: i for i, n in enumerate(TARGET_NAMES)}


# ------------------------------------------------------------------------------ many trials
def _one(airway: Airway, spec: RobotSpec, target: str, mode: str, task: str, config: NavigationConfig,
         seed: int, keep_frames: bool, detector: Any, model: Any = None) -> TargetResult:
    if model is not None and mode == "assisted":
        import torch

        torch.set_num_threads(1)  # one trial per core
    return navigate_target(airway, spec, target, mode, task, config, seed, detector=detector, keep_frames=keep_frames,
                           model=model)


def _mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def summarize(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Totals over the trials: targets reached, contacts per trial (mean, std over all trials),
    time (mean, std over the reached ones), the smallest clearance."""
    contacts = [r["wall_contacts"] for r in records]
    times = [r["time_s"] for r in records if r["reached"]]
    cm, cs = _mean_std(contacts)
    tm, tsd = _mean_std(times)
    return {
        "n_targets": len(records),
        "reached": int(sum(bool(r["reached"]) for r in records)),
        "wall_contacts_mean": cm,
        "wall_contacts_std": cs,
        "wall_contacts_total": int(sum(contacts)),
        "time_s_mean_reached": tm,
        "time_s_std_reached": tsd,
        "path_length_m_mean": _mean_std([r["path_length_m"] for r in records])[0],
        "min_clearance_m": float(min(r["min_clearance_m"] for r in records)) if records else None,
    }


def resolve_targets(airway: Airway, targets: str | Sequence[str]) -> list[str]:
    """``"all"`` or names (a sequence, or one comma-separated string) -> target names, checked."""
    if isinstance(targets, str):
        names = [t.strip() for t in targets.split(",") if t.strip()]
    else:
        names = [str(t) for t in targets]
    if names == ["all"]:
        return [t.name for t in airway.targets]
    if not names:
        raise ValueError("targets must be 'all' or a list of target names")
    known = {t.name for t in airway.targets}
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"unknown targets {bad}; accepted: 'all' or {', '.join(sorted(known))}")
    return names


def run_navigation(airway: Airway, spec: RobotSpec, out_dir: str | os.PathLike[str] | None, mode: str = "assisted",
                   task: str = "balanced", targets: str | Sequence[str] = "all", seed: int = 0,
                   config: NavigationConfig | None = None, jobs: int = 1, progress: bool = True,
                   figures: bool = True, gif: bool = True, detector: Any = None,
                   phantom_info: Mapping[str, Any] | None = None, model: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Run one trial per target (in parallel with joblib when ``jobs`` > 1) and write
    ``DIR/summary.json``, ``DIR/phantom.json``, ``DIR/<name>.npz`` and the figures.  Returns the
    summary.  Results do not depend on ``jobs``.  ``out_dir=None`` writes nothing.  model : a
    trained residual model folder for the assisted controller (see :func:`navigate_target`;
    loaded once per worker)."""
    cfg = NavigationConfig() if config is None else config
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    if mode == "joystick" and task != "balanced":
        raise ValueError("the joystick mode has no task manager: task must be 'balanced'")
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs == 0 or jobs < -1:
        raise ValueError(f"jobs must be a positive integer or -1 (all cores), got {jobs!r}")
    names = resolve_targets(airway, targets)
    if model is not None:
        from ..sim.runner import _load_model

        model = str(model)
        ShapeCorrectedModel(with_extension_limit(spec, cfg.extension_limit), _load_model(model))  # fail early
    keep = [i == 0 and figures for i in range(len(names))]
    tasks = [(airway, spec, n, mode, task, cfg, int(seed), keep[i], detector, model) for i, n in enumerate(names)]
    if jobs == 1:
        gen = (_one(*a) for a in tasks)
    else:
        from joblib import Parallel, delayed

        gen = Parallel(n_jobs=int(jobs), return_as="generator")(delayed(_one)(*a) for a in tasks)
    results: list[TargetResult] = []
    label = f"{mode}" + (f"/{task}" if mode == "assisted" else "")
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn(f"[bold]navigate[/bold] {label}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("{task.fields[last]}")) as bar:
            job = bar.add_task(label, total=len(tasks), last="")
            for r in gen:
                results.append(r)
                rec = r.record
                bar.update(job, advance=1, last=f"{rec['name']}: {'reached' if rec['reached'] else 'NOT reached'}, "
                                                f"{rec['wall_contacts']} contacts, {rec['time_s']:.1f} s")
    else:
        results = list(gen)
    order = {n: i for i, n in enumerate(names)}
    results.sort(key=lambda r: order[r.record["name"]])
    records = [r.record for r in results]
    summary = {
        "format": "cwbc-navigation",
        "version": 1,
        "mode": mode,
        "task": task if mode == "assisted" else None,
        "seed": int(seed),
        "phantom": dict(phantom_info or {"scale": airway.scale}),
        "robot": spec.name,
        "body_radius_m": float(spec.plant.rod_radius),
        "config": cfg.to_dict(),
        "controller_model": "kinematic" if model is None or mode != "assisted" else f"learned: {model}",
        "targets": records,
        "totals": summarize(records),
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        airway.save(out / "phantom.json")
        for r in results:
            save_npz_atomic(out / f"{r.record['name']}.npz", **r.log)
        if figures:
            from .figures import plot_camera_frames, plot_navigation_paths, write_run_gif

            setup = _setup(mode, summary["config"], summary["controller_model"], summary["phantom"])
            named = f"{label} ({setup})" if setup else label
            plot_navigation_paths(airway, results, out / "paths.png", title=f"{named}: tip paths")
            if results and results[0].frames:
                plot_camera_frames(results[0].frames, out / "camera_frames.png",
                                   title=f"{named}, {results[0].record['name']}: camera frames")
            if gif and results:
                write_run_gif(airway, results[0], out / f"{results[0].record['name']}.gif")
        write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


#: The paper's Table (Kasaei et al. 2025, bronchoscopy experiment): contacts per trial (mean, std),
#: targets reached of 18, time (mean, std) in seconds; the modes' relative changes vs balanced.
PAPER = {
    "joystick": {"contacts": (7.4, 2.0), "reached": 12, "time_s": (61.0, 8.0)},
    "assisted": {"contacts": (2.3, 1.1), "reached": 18, "time_s": (54.0, 6.0)},
    "clearance_vs_balanced_contacts": -0.30,
    "advance_vs_balanced_time": -0.10,
}

STUDY_RUNS = (("joystick", "balanced"), ("assisted", "balanced"), ("assisted", "clearance"), ("assisted", "advance"))


def _fmt(mean: float | None, std: float | None, digits: int = 1) -> str:
    if mean is None:
        return "-"
    return f"{mean:.{digits}f} +- {std:.{digits}f}" if std is not None else f"{mean:.{digits}f}"


def _brief(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    keys = ("name", "reached", "wall_contacts", "time_s", "min_clearance_m")
    return [{k: r[k] for k in keys} for r in records]


def paired(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Compare two runs target by target: on the targets both reached, the total time of ``a``
    relative to ``b`` (``time_change``, a fraction), and over all common targets the mean of each
    trial's smallest clearance (m).  Means over different sets of reached targets mislead when
    one mode fails on the hard targets the other reaches slowly."""
    ra, rb = {r["name"]: r for r in a}, {r["name"]: r for r in b}
    common = [n for n in ra if n in rb]
    both = [n for n in common if ra[n]["reached"] and rb[n]["reached"]]
    ta, tb = sum(ra[n]["time_s"] for n in both), sum(rb[n]["time_s"] for n in both)
    return {"both_reached": len(both), "n_common": len(common),
            "time_change": (ta / tb - 1.0) if both and tb > 0 else None,
            "mean_min_clearance_m": (float(np.mean([ra[n]["min_clearance_m"] for n in common])) if common else None,
                                     float(np.mean([rb[n]["min_clearance_m"] for n in common])) if common else None)}


def _setup(mode: str, cfg: Mapping[str, Any] | None, controller_model: str | None = None,
           phantom: Mapping[str, Any] | None = None) -> str:
    """How a run departs from the default set-up ("" when it does not): a randomized or loaded
    phantom (``phantom``: the summary's record of it), the plant, and for the assisted mode the
    learned model, the shape feedback and the safety filter."""
    cfg = cfg or {}
    phantom = phantom or {}
    plant = cfg.get("plant", "nominal")
    parts = []
    if phantom.get("seed") is not None:
        parts.append(f"phantom seed {phantom['seed']}")
    elif phantom.get("file"):
        parts.append(f"phantom from {Path(str(phantom['file'])).name}")
    if plant != "nominal":
        parts.append(f"{plant} plant")
    if mode == "assisted":
        if controller_model and controller_model != "kinematic":
            parts.append("learned model")
        if plant != "nominal" and not cfg.get("shape_feedback", True):
            parts.append("no shape feedback")
        if "shield_margin" in cfg and cfg["shield_margin"] is None:
            parts.append("no safety filter")
    return ", ".join(parts)


def study_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of the study (ours beside the paper's); a run that departs from the
    default set-up (plant, shape feedback, safety filter) says so after its label."""
    lines = ["| mode | wall contacts / trial | reached | time to target (s) | min clearance (mm) | paper contacts | paper reached | paper time (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["totals"]
        p = PAPER["joystick"] if r["mode"] == "joystick" else (PAPER["assisted"] if r["task"] == "balanced" else None)
        pc = _fmt(*p["contacts"]) if p else "-"
        pr = f"{p['reached']}/18" if p else "-"
        pt = _fmt(*p["time_s"], digits=0) if p else "-"
        label = r["label"] + (f" ({r['setup']})" if r.get("setup") else "")
        lines.append(f"| {label} | {_fmt(t['wall_contacts_mean'], t['wall_contacts_std'])} | {t['reached']}/{t['n_targets']} | "
                     f"{_fmt(t['time_s_mean_reached'], t['time_s_std_reached'])} | {t['min_clearance_m'] * 1e3:.1f} | {pc} | {pr} | {pt} |")
    by = {(r["mode"], r["task"]): r["totals"] for r in rows}
    bal = by.get(("assisted", "balanced"))
    notes = []
    if bal and ("assisted", "clearance") in by and bal["wall_contacts_mean"]:
        c = by[("assisted", "clearance")]["wall_contacts_mean"]
        notes.append(f"clearance vs balanced: contacts {100 * (c / bal['wall_contacts_mean'] - 1):+.0f} % (paper -30 %)")
    elif bal and ("assisted", "clearance") in by:
        c = by[("assisted", "clearance")]["wall_contacts_mean"]
        notes.append(f"clearance vs balanced: contacts {c:.2f} vs {bal['wall_contacts_mean']:.2f} per trial (paper -30 %)")
    if bal and ("assisted", "advance") in by and bal["time_s_mean_reached"] and by[("assisted", "advance")]["time_s_mean_reached"]:
        a = by[("assisted", "advance")]["time_s_mean_reached"]
        notes.append(f"advance vs balanced: time {100 * (a / bal['time_s_mean_reached'] - 1):+.0f} % (paper -10 %)")
    recs = {(r["mode"], r["task"]): r.get("targets") for r in rows}
    base = recs.get(("assisted", "balanced"))
    for task in ("clearance", "advance"):
        other = recs.get(("assisted", task))
        pr = paired(other, base) if base and other else None
        if pr and pr["n_common"]:
            ch = pr["time_change"]
            ca, cb = pr["mean_min_clearance_m"]
            notes.append(f"{task} vs balanced, target by target: time {'-' if ch is None else f'{100 * ch:+.0f} %'} on the "
                         f"{pr['both_reached']} targets both reached; mean smallest clearance per trial {1e3 * ca:.2f} vs "
                         f"{1e3 * cb:.2f} mm")
    return "\n".join(lines) + ("\n\n" + "\n".join(f"- {n}" for n in notes) if notes else "") + "\n"


def study_from_dirs(out_dir: str | os.PathLike[str], runs: Sequence[tuple[str, str]] = STUDY_RUNS) -> dict[str, Any]:
    """Rebuild ``DIR/study.md``, ``study.json`` and ``modes.png`` from the ``summary.json`` of each
    run folder already in ``DIR`` (for example after re-running one mode with
    ``cwbc broncho navigate --out DIR/<run>``).  Runs without a summary are skipped; a summary
    whose mode or task does not match its folder is an error."""
    out = Path(out_dir)
    rows = []
    for mode, task in runs:
        label = mode if mode == "joystick" else f"assisted-{task}"
        f = out / label / "summary.json"
        if not f.exists():
            continue
        try:
            s = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from None
        if s.get("format") != "cwbc-navigation" or s.get("mode") != mode or (mode == "assisted" and s.get("task") != task):
            raise ValueError(f"{f}: expected a cwbc-navigation summary of {mode}{'/' + task if mode == 'assisted' else ''}")
        rows.append({"label": label, "mode": mode, "task": task if mode == "assisted" else None, "totals": s["totals"],
                     "seed": s.get("seed"), "phantom": s.get("phantom"), "targets": _brief(s["targets"]),
                     "setup": _setup(mode, s.get("config"), s.get("controller_model"), s.get("phantom"))})
    if not rows:
        raise ValueError(f"no run summaries under {out} (expected {', '.join(m if m == 'joystick' else 'assisted-' + t for m, t in runs)})")
    return _write_study(out, rows)


def _write_study(out: Path, rows: list[dict[str, Any]], seed: int | None = None,
                 phantom_info: Mapping[str, Any] | None = None) -> dict[str, Any]:
    from .figures import plot_mode_table

    table = study_table(rows)
    study = {"format": "cwbc-navigation-study", "version": 1, "seed": seed if seed is not None else rows[0].get("seed"),
             "phantom": dict(phantom_info or rows[0].get("phantom") or {}), "runs": rows, "paper": dict(PAPER),
             "table": table}
    out.mkdir(parents=True, exist_ok=True)
    plot_mode_table(rows, out / "modes.png")
    write_text_atomic(out / "study.md", table)
    write_text_atomic(out / "study.json", json.dumps(study, indent=2) + "\n")
    return study


def run_study(airway: Airway, spec: RobotSpec, out_dir: str | os.PathLike[str], targets: str | Sequence[str] = "all",
              seed: int = 0, config: NavigationConfig | None = None, jobs: int = 1, progress: bool = True,
              runs: Sequence[tuple[str, str]] = STUDY_RUNS, phantom_info: Mapping[str, Any] | None = None,
              model: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The paper's bronchoscopy table: every (mode, task) of ``runs`` on the same targets and seed,
    each into ``DIR/<mode>[-<task>]/`` (see :func:`run_navigation`), plus ``DIR/study.json``,
    ``DIR/study.md`` (the table beside the paper's) and ``DIR/modes.png``.  model : the assisted
    controller's learned model (folder), see :func:`run_navigation`."""
    out = Path(out_dir)
    rows = []
    for mode, task in runs:
        label = mode if mode == "joystick" else f"assisted-{task}"
        s = run_navigation(airway, spec, out / label, mode=mode, task=task, targets=targets, seed=seed, config=config,
                           jobs=jobs, progress=progress, phantom_info=phantom_info, model=model)
        rows.append({"label": label, "mode": mode, "task": task if mode == "assisted" else None, "totals": s["totals"],
                     "targets": _brief(s["targets"]), "setup": _setup(mode, s.get("config"), s.get("controller_model"), s.get("phantom"))})
    return _write_study(out, rows, seed=int(seed), phantom_info=phantom_info)
