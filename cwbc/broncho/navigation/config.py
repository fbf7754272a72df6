"""Settings of a navigation trial: the modes, tasks and plants, :class:`NavigationConfig`, and the
robot limits and the insertion stage's lead the settings imply (SI units)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..._checks import bounded, choice, flag, validate_fields
from ...plant import PLANT_KINDS
from ...robot import RobotSpec
from .joystick import JoystickParams

__all__ = [
    "MODES",
    "ASSISTED_MODES",
    "TASKS",
    "PLANTS",
    "WALLS",
    "NavigationConfig",
    "check_mode_task",
    "is_assisted",
    "with_extension_limit",
]

#: The navigation modes: the framework (whole-body MPPI), the joystick operator, and the tip-only
#: ablation (the same assisted pipeline with :class:`cwbc.control.baselines.TipMPPI`).
MODES = ("assisted", "joystick", "assisted-tip")

#: The modes that run the assisted pipeline (perception, task manager, insertion policy, safety
#: filter); they differ in the MPPI.
ASSISTED_MODES = ("assisted", "assisted-tip")


TASKS = ("balanced", "clearance", "advance")


PLANTS = PLANT_KINDS  # the plants by name: cwbc.plant.PLANT_KINDS

WALLS = ("rigid", "compliant")  # the wall models (NavigationConfig.wall)


def check_mode_task(mode: str, task: str) -> None:
    """ValueError naming the accepted values unless ``mode`` is one of :data:`MODES` and ``task``
    one of :data:`TASKS`."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")


def is_assisted(mode: str) -> bool:
    """Whether ``mode`` runs the assisted pipeline (one of :data:`ASSISTED_MODES`)."""
    return mode in ASSISTED_MODES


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
    ``clearance_extra``) [0.0005 m: the segmental bronchi leave only 2-6 mm per side, and 1.5 mm
    makes the barrier infeasible there (+129 % contacts in the study)].
    wall_grid_spacing : of the roadmap wall's grid [0.0015 m].
    samples / horizon : MPPI [500, 10].  camera_fov_deg / image_size : tip camera [100 degrees,
    128 px].  monocular : parameters of :class:`cwbc.broncho.camera.MonocularDepth` [None: its
    defaults].  joystick : :class:`JoystickParams`.  release : contact hysteresis of the
    ``wall_contacts`` count [5e-4 m].  episode_gap : a contact episode ends once the body has
    been clear of the wall (clearance >= 0) for this long (:class:`~cwbc.broncho.insertion.ContactEpisodes`)
    [1.0 s].  perception_noise_px : the error of the lumen centre's position in the image (pixels,
    Gaussian per axis and detection), the same in every mode [2.0 px: the operator's estimate of
    the lumen centre; the assisted mode's detector gets the same].  registration_error : the
    target registration error of the CT roadmap (RMS displacement of its centreline points, m):
    the roadmap that the assisted controller, the safety filter, the trail centring and the
    route guide use is the airway moved by a random rigid transform of this size
    (:func:`~cwbc.broncho.airway.registration.misregister`; drawn from the trial's seeds), while
    the true airway judges contacts, clearances and reaching and renders the camera images
    [0.0: the roadmap is the airway].  reregistration : the assisted mode estimates the
    roadmap's offset from the patient near the tip from the camera (the openings it sees
    against those the roadmap predicts,
    :class:`~cwbc.broncho.navigation.reregistration.CameraReregistration`) and moves the
    roadmap's wall and route back by it [False].  reregistration_prior / reregistration_memory
    : the estimate's prior standard deviation per axis [0.002 m] and its memory's time constant
    [15 s].
    max_penetration : the wall's give before it stops the body [0.001 m].  shield_margin : the
    assisted mode's safety filter keeps the body this far from the roadmap's wall (see
    :func:`~cwbc.broncho.navigation.safety._shield`) [0.0005 m; None: no filter].  extension_limit : the segments' extension
    bounds in the airway, +- this (see :func:`with_extension_limit`) [0.01 m; None: the robot's].
    min_lead : the insertion stage keeps the base this far behind the trail's end (see
    :class:`~cwbc.broncho.insertion.InsertionStage`) [None: the shortest the body can be, the rest
    length less ``extension_limit`` per segment, 120 mm on the default robot; half the rest length
    without an extension limit].  Half the rest length would let the stage push the base to 75 mm
    behind a tip that does not advance, folding the 150 mm body into an S or a loop between them
    (at the turn from LMB into LUL).
    heading_length / heading_hold : after the insertion has been stuck and backed off, the retry
    aims the tip at the chosen lumen: during each back-off and for ``heading_hold`` seconds after
    it [15 s] the last ``heading_length`` of the shape reference is laid along the goal direction,
    ending at the tip reference (see :func:`~cwbc.broncho.navigation.assisted._heading_reference`)
    [0.03 m; 0: never].  The plain follow-the-leader reference asks for almost no turn (it follows
    the current body, and the tip reference lies a few millimetres ahead along the tip's own
    tangent): in the sharp turn into the lingula the distal segment curls instead of turning, and
    every retry does the same (LB4 fails on every seed with ``heading_length`` 0).  The heading
    is asked for only while retrying because asking for it all the time turns the tip toward the
    right upper lobe's opening from the main bronchus, before reaching it, and it stalls at its
    wall (RB1-RB3 fail on both seeds).
    barrier_follow : the MPPI's wall barrier follows the body where it has less room than the
    barrier keeps (``clearance_extra`` plus the weights' ``clearance_margin``, 2 mm): its clearance
    is lowered to the room the body has now on the roadmap less this slack per control step, never
    below the safety filter's margin (see :func:`~cwbc.broncho.navigation.assisted.barrier_lift`)
    [None: off, the barrier keeps its clearance].  Inside the barrier's clearance every MPPI sample
    is barred, and the step only minimizes the violation: the tip and shape references count for
    nothing, the body shrinks and bends away from the wall while the insertion pushes the base,
    and the trial stalls in the back-off / retry loop (unseen phantoms, 2 mm registration error,
    re-registered: every sample barred in 90-100 % of the steps of the stalls).
    trail_centring : the assisted mode records the tip's position for the trail (the path the
    base will follow) pulled up the roadmap wall's gradient until it has this much room (m), when
    it has less [0.003 m; 0: the tip's raw position].  The shaft follows the trail: on a raw trail,
    where the tip passes close to the wall the base later carries the proximal segment into the
    filter's margin and the insertion is held back (LB5, seed 0: stuck 15 mm short from 80 s on).
    plant : what the robot's body really does, the truth the metrics, the camera and the wall
    see (:class:`~cwbc.broncho.navigation.plant.AirwayPlant`) ["nominal": the kinematic model, the controller's own model;
    "cosserat": the Cosserat rod of :class:`cwbc.plant.CosseratPlant` with the material and
    tendon coupling of ``spec.plant``, under ``gravity``].  gravity : in the phantom's frame
    (m/s^2) for the Cosserat plant [(0, -9.81, 0): the patient lies supine, -y is posterior].
    shape_feedback : the assisted mode measures the body's shape (shape sensing) and adds the
    offset between the measured and the modelled backbone to the model it predicts with (MPPI
    and safety filter; offset-free MPC's constant-disturbance estimate) [True; no effect with
    the nominal plant, whose offset is zero].
    wall : "rigid" (the wall stops a step that pushes the body more than ``max_penetration`` into
    it) or "compliant" (the body is the contact rod of :class:`cwbc.plant.contact.ContactRod`,
    pushed back by the true airway; it is never stopped, and its penetration is measured, not
    capped; see :class:`~cwbc.broncho.navigation.plant.AirwayPlant`) ["rigid"].
    contact_points_per_segment : sampling of the metrics [10].  log_frames : camera frames kept
    for the figure [8].
    """

    dt: float = bounded(0.05, gt=0, unit="s")
    time_limit: float = bounded(100.0, gt=0, unit="s")
    camera_period: float = bounded(0.4, gt=0, unit="s")
    lookahead: float = bounded(0.04, gt=0, unit="m")
    final_approach: float = bounded(0.06, gt=0, unit="m")
    max_selection_angle_deg: float = bounded(50.0, gt=0, le=180, unit="degrees")
    reach_fraction: float = bounded(0.5, gt=0)
    clearance_extra: float = bounded(0.001, ge=0, unit="m")
    tip_lead: float = bounded(0.008, ge=0, unit="m")
    centre_clearance: float = bounded(0.004, ge=0, unit="m")
    goal_hold: float = bounded(1.0, gt=0, unit="s")
    goal_tau: float = bounded(0.5, gt=0, unit="s")
    rate_limit: float = bounded(0.01, gt=0, unit="m/s")
    distal_shape_scale: float = bounded(10.0, ge=0)
    clearance_mode_extra: float = bounded(0.0005, ge=0, unit="m")
    wall_grid_spacing: float = bounded(0.0015, gt=0, unit="m")
    samples: int = bounded(500, ge=2, integer=True)
    horizon: int = bounded(10, ge=1, integer=True)
    camera_fov_deg: float = bounded(100.0, gt=0, unit="degrees")
    image_size: int = bounded(128, ge=16, integer=True, unit="px")
    monocular: Mapping[str, Any] | None = None
    joystick: JoystickParams = JoystickParams()
    release: float = bounded(5e-4, ge=0, unit="m")
    episode_gap: float = bounded(1.0, ge=0, unit="s")
    perception_noise_px: float = bounded(2.0, ge=0, unit="px")
    registration_error: float = bounded(0.0, ge=0, unit="m")
    reregistration: bool = flag(False)
    reregistration_prior: float = bounded(0.002, gt=0, unit="m")
    reregistration_memory: float = bounded(15.0, gt=0, unit="s")
    max_penetration: float = bounded(0.001, ge=0, unit="m")
    shield_margin: float | None = bounded(0.0005, ge=0, optional=True, unit="m")
    extension_limit: float | None = bounded(0.01, gt=0, optional=True, unit="m")
    min_lead: float | None = bounded(None, ge=0, optional=True, unit="m")
    heading_length: float = bounded(0.03, ge=0, unit="m")
    heading_hold: float = bounded(15.0, ge=0, unit="s")
    trail_centring: float = bounded(0.003, ge=0, unit="m")
    barrier_follow: float | None = bounded(None, ge=0, optional=True, unit="m")
    plant: str = choice("nominal", PLANTS)
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    shape_feedback: bool = flag(True)
    wall: str = choice("rigid", WALLS)
    contact_points_per_segment: int = bounded(10, ge=2, integer=True)
    log_frames: int = bounded(8, ge=0, integer=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.camera_period < self.dt - 1e-12:
            raise ValueError(f"camera_period ({self.camera_period} s) must be >= dt ({self.dt} s)")
        if not isinstance(self.joystick, JoystickParams):
            raise ValueError(f"joystick must be a JoystickParams, got {type(self.joystick).__name__}")
        g = np.asarray(self.gravity, dtype=float) if not isinstance(self.gravity, str) else np.array([np.nan])
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2, phantom frame), got {self.gravity!r}")
        object.__setattr__(self, "gravity", tuple(float(x) for x in g))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["monocular"] = dict(self.monocular) if self.monocular else None
        return d


def with_extension_limit(spec: RobotSpec, limit: float | None) -> RobotSpec:
    """``spec`` with every segment's extension bounds narrowed to ``[-limit, limit]`` (m; None:
    unchanged).  In the airway the insertion stage keeps the base ``min_lead`` behind the trail's
    end; a body shortened below that by its extensions stops drawing the trail and the insertion
    deadlocks (measured: dL at -30 mm on LB6 and LB10), so navigation drives the robot with little
    extension."""
    if limit is None:
        return spec
    segs = tuple(
        dataclasses.replace(g, dl_limits=(max(g.dl_limits[0], -limit), min(g.dl_limits[1], limit)))
        for g in spec.segments
    )
    return dataclasses.replace(spec, segments=segs)


def _min_lead(spec: RobotSpec, cfg: NavigationConfig) -> float:
    """How far the insertion stage keeps the base behind the trail's end (m): ``cfg.min_lead``,
    or by default the shortest the body can be (the rest length less ``extension_limit`` per
    segment; half the rest length without a limit)."""
    if cfg.min_lead is not None:
        return cfg.min_lead
    if cfg.extension_limit is None:
        return 0.5 * spec.rest_length
    return max(0.0, spec.rest_length - spec.n_segments * cfg.extension_limit)
