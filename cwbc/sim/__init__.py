"""Simulation: references, moving obstacles, scenarios, the closed-loop runner, metrics, plots.

>>> from cwbc.sim import simulate, SimConfig
>>> # simulate(RobotSpec.default(), "circle", n_trials=2, out="results/circle")  # MPPI by default
"""

from ..metrics import aggregate, settling_time, shape_errors, timing_metrics, tip_errors, tracking_metrics
from ..plant import NominalPlant, Plant
from ..references import (
    TRACKING_KINDS,
    AnalyticReference,
    ReachabilityReport,
    Reference,
    SampledReference,
    check_reachability,
    load_csv_reference,
    make_reference,
)
from ..teleop import VirtualRobot, VirtualTrajectory, command_complexity
from .config import MPPIFactory, SimConfig, load_config_file
from .obstacles import CLEARANCE_THRESHOLD, MovingSpheres, OscillatingSphere, dynamic_obstacles, sphere_clearance
from .runner import ScenarioResult, run_scenario, run_trials, simulate, trial_seeds
from .scenarios import (
    SCENARIO_NAMES,
    SCENARIOS,
    Scenario,
    TrialSetup,
    file_scenario,
    get_scenario,
    resolve_scenarios,
    teleop_trial,
)
from .teleop_report import replay_control
from .trial import TrialResult, run_trial

__all__ = [
    "aggregate",
    "settling_time",
    "shape_errors",
    "tip_errors",
    "timing_metrics",
    "tracking_metrics",
    "CLEARANCE_THRESHOLD",
    "MovingSpheres",
    "OscillatingSphere",
    "dynamic_obstacles",
    "sphere_clearance",
    "TRACKING_KINDS",
    "AnalyticReference",
    "ReachabilityReport",
    "Reference",
    "SampledReference",
    "check_reachability",
    "load_csv_reference",
    "make_reference",
    "MPPIFactory",
    "NominalPlant",
    "Plant",
    "ScenarioResult",
    "SimConfig",
    "TrialResult",
    "run_scenario",
    "run_trial",
    "run_trials",
    "simulate",
    "trial_seeds",
    "load_config_file",
    "SCENARIO_NAMES",
    "SCENARIOS",
    "Scenario",
    "TrialSetup",
    "file_scenario",
    "get_scenario",
    "resolve_scenarios",
    "VirtualRobot",
    "VirtualTrajectory",
    "command_complexity",
    "teleop_trial",
    "replay_control",
]
