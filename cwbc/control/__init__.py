"""Controllers: the whole-body objective, obstacle geometry and the MPPI solver.

>>> import numpy as np
>>> from cwbc import RobotSpec, tip
>>> from cwbc.control import MPPI, MPPIConfig, CostWeights, Sphere
>>> spec = RobotSpec.default()
>>> ctrl = MPPI(spec, MPPIConfig(seed=1), CostWeights())
>>> q = spec.zero()
>>> for _ in range(30):  # reach a point, keeping 2 cm from a sphere
...     q = ctrl.step(q, tip_ref=[0.04, 0.0, 0.13], obstacles=[Sphere([0.0, 0.05, 0.1], 0.01)])
>>> bool(np.linalg.norm(tip(spec, q) - [0.04, 0.0, 0.13]) < 1e-3)
True

``ctrl.set_weights(w_tip=...)`` and ``ctrl.set_bounds(q_min, q_max)`` change the objective and
the bounds at run time; ``ctrl.last_info`` holds the diagnostics of the last step.
"""

from .interface import ControlInfo, Controller
from .costs import CostWeights, horizon_cost, obstacle_penalty, tip_nullspace_projector
from .linearized_cost import LinearizedCost
from .mppi import MPPI, ROLLOUTS, MPPIConfig, StepInfo
from .gradient_mpc import GradientMPC, MPCConfig, MPCFromMPPI, MPCStepInfo, MPPIFromMPC
from .baselines import JacobianPD, PDConfig, PDStepInfo, TipMPPI
from .policy import LearnedPolicy, PolicyConfig, load_policy, train_policy
from .obstacles import Capsule, ObstacleSet, SDFObstacle, Sphere, as_obstacle_set, point_segment_distance
from .task_manager import MODES, Change, Command, ManagedController, ModeSettings, TaskManager, parse_command

__all__ = [
    "Controller",
    "ControlInfo",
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
    "ModeSettings",
    "TaskManager",
    "parse_command",
]
