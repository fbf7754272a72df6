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
  (:func:`~cwbc.broncho.navigation.assisted._follow_reference`), so a retreat asks for no new shape;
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
* a safety filter (:func:`~cwbc.broncho.navigation.safety._shield`) checks the MPPI's command and the insertion against the same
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
A human operator model (:class:`JoystickOperator`) looks at the same camera image (with the same
perception noise) and drives the robot as a flexible bronchoscope (:class:`TipSteering`): the
lever bends the distal segment, the bending section, toward the lumen it aims at (between the
two orifices of a bifurcation still far ahead, into the chosen one at the carina); the proximal
segments are a passive shaft lying along the path the tip has travelled (no shape plan, no wall
model, no whole-body awareness).  It pushes the insertion only with the aim near the image
centre, pulling back on red-out or when stuck; the path ahead of a tip that pulled back is
forgotten (:meth:`~cwbc.broncho.insertion.Trail.truncate`).  See :class:`JoystickParams` for
its parameters and their sources.

Tip-only ablation
-----------------
``assisted-tip``: the assisted pipeline (perception, task manager, insertion policy, safety
filter, trail centring) with :class:`cwbc.control.baselines.TipMPPI` in place of the whole-body
MPPI: no shape term (the follow-the-leader reference is not tracked) and no obstacle term (the
tip-only MPPI drops the wall it is given); the safety filter still checks every step against
the roadmap's wall.  It is the paper's claim as an ablation: what the whole-body terms add.

Perception noise and registration error (every mode)
----------------------------------------------------
Every mode gets the same perception noise, ``perception_noise_px`` (2 px Gaussian per axis on
each detection's centre, from the operator's random stream).  ``registration_error`` (m)
misregisters the CT roadmap -- what the route guide, the assisted controller's wall, the trail
centring and the safety filter use -- by a random rigid transform of that target registration
error (:func:`cwbc.broncho.airway.misregister`, drawn from the trial's seeds, so the same for
every mode of a (seed, target)); the true airway judges contacts, clearance and reaching and
renders the camera images.

Metrics (per trial; :class:`~cwbc.broncho.insertion.ContactMonitor` against the **whole** true
tree, exact distances, ``contact_points_per_segment`` points per segment, the same in every
mode): ``reached`` (the tip within ``reach_fraction`` of the target branch's end radius from
the target point before ``time_limit``), ``contact_episodes`` (a touch, clearance < 0, starts
one; it ends once the body has been clear for ``episode_gap``, 1 s), ``wall_contacts`` (rising
edges of body clearance < 0 with the ``release`` hysteresis: counts chatter), ``max_penetration_m``
(the deepest the body went into the wall, >= 0), ``min_clearance_m`` (smallest
body-surface-to-wall distance), ``time_s`` (simulated seconds to reach, or the time limit),
``path_length_m`` (distance travelled by the tip), ``registration`` (the roadmap's transform
and its measured TRE).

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
(:func:`~cwbc.broncho.navigation.plant._wall_blocks`); contacts are counted, not simulated as forces.

The package, one module per part of the loop: :mod:`~cwbc.broncho.navigation.config` (the
settings), :mod:`~cwbc.broncho.navigation.perception` (camera frame -> detections -> the chosen
opening; the route guide), :mod:`~cwbc.broncho.navigation.joystick` (the operator model),
:mod:`~cwbc.broncho.navigation.assisted` (the insertion policy and the follow-the-leader
references), :mod:`~cwbc.broncho.navigation.safety` (the safety filter),
:mod:`~cwbc.broncho.navigation.plant` (the body in the airway and its wall),
:mod:`~cwbc.broncho.navigation.episode` (one trial) and :mod:`~cwbc.broncho.navigation.study`
(one trial per target with its seeding, the result files, the study table).
"""

from .assisted import TASK_SETTINGS, InsertionPolicy, MovingWall, follow_the_leader
from .config import (
    ASSISTED_MODES,
    MODES,
    PLANTS,
    TASKS,
    WALLS,
    NavigationConfig,
    check_mode_task,
    is_assisted,
    with_extension_limit,
)
from .episode import TargetResult, run_trial
from .joystick import JoystickOperator, JoystickParams, TipSteering
from .perception import Observation, Perception, RouteGuide
from .plant import AirwayPlant, ShapeCorrectedModel
from .study import (
    ALL_RUNS,
    PAPER,
    STUDY_RUNS,
    TARGET_INDEX,
    TIP_RUN,
    navigate_target,
    paired,
    resolve_targets,
    run_navigation,
    run_study,
    study_from_dirs,
    study_runs,
    study_table,
    summarize,
    trial_seeds,
)

__all__ = [
    "MODES",
    "ASSISTED_MODES",
    "PLANTS",
    "WALLS",
    "TASKS",
    "TASK_SETTINGS",
    "PAPER",
    "STUDY_RUNS",
    "ALL_RUNS",
    "TIP_RUN",
    "TARGET_INDEX",
    "AirwayPlant",
    "ShapeCorrectedModel",
    "InsertionPolicy",
    "JoystickParams",
    "NavigationConfig",
    "Observation",
    "Perception",
    "RouteGuide",
    "JoystickOperator",
    "TipSteering",
    "MovingWall",
    "TargetResult",
    "check_mode_task",
    "is_assisted",
    "with_extension_limit",
    "follow_the_leader",
    "trial_seeds",
    "run_trial",
    "navigate_target",
    "run_navigation",
    "summarize",
    "resolve_targets",
    "paired",
    "study_table",
    "study_runs",
    "study_from_dirs",
    "run_study",
]
