"""Controllers: one interface, the whole-body objective, MPPI, the gradient MPC, the baselines
and the task manager.

Every controller is a :class:`Controller` (``reset(seed=None)``, ``step(q, tip_ref,
shape_ref=None, obstacles=None) -> q_next`` inside its bounds, ``info``: a
:class:`ControlInfo` of the last step).

>>> import numpy as np
>>> from cwbc import RobotSpec, tip
>>> from cwbc.control import MPPI, MPPIConfig, Controller, CostWeights, Sphere
>>> spec = RobotSpec.default()
>>> ctrl = MPPI(spec, MPPIConfig(seed=1), CostWeights())
>>> isinstance(ctrl, Controller)
True
>>> q = spec.zero()
>>> for _ in range(30):  # reach a point, keeping 2 cm from a sphere
...     q = ctrl.step(q, tip_ref=[0.04, 0.0, 0.13], obstacles=[Sphere([0.0, 0.05, 0.1], 0.01)])
>>> bool(np.linalg.norm(tip(spec, q) - [0.04, 0.0, 0.13]) < 1e-3)
True

``ctrl.set_weights(w_tip=...)`` and ``ctrl.set_bounds(q_min, q_max)`` change the objective and
the bounds at run time; ``ctrl.info`` holds the diagnostics of the last step.

Modules: :mod:`.interface` (the protocol and the info), :mod:`.validation` (inputs, bounds),
:mod:`.costs` and :mod:`.linearized_cost` (the objective), :mod:`.mppi`, :mod:`.gradient_mpc`
(with the MPPI/MPC pairs), :mod:`.baselines` and :mod:`.policy` (the comparison baselines),
:mod:`.modes` and :mod:`.task_manager` (online re-weighting).
"""

from ..geometry import Capsule, ObstacleSet, SDFObstacle, Sphere, as_obstacle_set, point_segment_distance
from .baselines import JacobianPD, PDConfig, PDStepInfo, TipMPPI
from .costs import CostWeights, horizon_cost, obstacle_penalty, tip_nullspace_projector
from .feedback import ShapeCorrectedModel, ShapeFeedback, ShapeSensing
from .gradient_mpc import GradientMPC, MPCConfig, MPCFromMPPI, MPCStepInfo, MPPIFromMPC
from .interface import ControlInfo, Controller
from .linearized_cost import LinearizedCost
from .modes import MODES, Change, Command, ModeSettings
from .mppi import MPPI, ROLLOUTS, MPPIConfig, StepInfo
from .policy import LearnedPolicy, PolicyConfig, load_policy, train_policy
from .registry import CONTROLLER_NAMES, make_controller
from .task_manager import ManagedController, ManagedStepInfo, TaskManager

__all__ = [
    "CONTROLLER_NAMES",
    "make_controller",
    "Controller",
    "ControlInfo",
    "ShapeCorrectedModel",
    "ShapeFeedback",
    "ShapeSensing",
    "MPPI",
    "MPPIConfig",
    "StepInfo",
    "ROLLOUTS",
    "CostWeights",
    "LinearizedCost",
    "horizon_cost",
    "obstacle_penalty",
    "tip_nullspace_projector",
    "Sphere",
    "Capsule",
    "ObstacleSet",
    "SDFObstacle",
    "as_obstacle_set",
    "point_segment_distance",
    "GradientMPC",
    "MPCConfig",
    "MPCStepInfo",
    "MPCFromMPPI",
    "MPPIFromMPC",
    "JacobianPD",
    "PDConfig",
    "PDStepInfo",
    "TipMPPI",
    "PolicyConfig",
    "LearnedPolicy",
    "train_policy",
    "load_policy",
    "MODES",
    "Change",
    "Command",
    "ManagedController",
    "ManagedStepInfo",
    "ModeSettings",
    "TaskManager",
]
