"""Bronchoscopy application.

* :mod:`cwbc.broncho.airway` -- the procedural airway phantom (anatomy tables, generation, the
  tree with its round-cone lumen and signed distance, the figure; 18 targets);
* :mod:`cwbc.broncho.camera` -- the tip camera: pinhole model, depth rendering, a simulated
  monocular depth;
* :mod:`cwbc.broncho.lumen` -- lumen detectors (classical, ONNX), back-projection, centreline
  estimate, path;
* :mod:`cwbc.broncho.insertion` -- the follow-the-leader insertion stage and wall contacts;
* :mod:`cwbc.broncho.navigation` -- joystick vs assisted navigation trials and the study (config,
  perception, joystick operator, assisted policy, safety filter, plant, episode, study);
* :mod:`cwbc.broncho.figures` -- their figures.

>>> from cwbc.broncho import make_airway
>>> airway = make_airway(rng=1)
>>> len(airway.targets)
18
>>> bool(airway.signed_distance(airway.target("RB1").point) > 0)  # positive inside the lumen
True
"""

from .airway import (
    BRANCH_TABLE,
    DEFAULT_SCALE,
    LEVELS,
    TARGET_NAMES,
    Airway,
    Branch,
    GridSDF,
    Level,
    PhantomConfig,
    Target,
    export_phantom,
    level_of,
    load_phantom,
    make_airway,
    plot_airway,
    round_cone_sd,
    save_phantom,
    scale_for_robot,
)
from .camera import CameraPose, DepthFrame, MonocularDepth, PinholeCamera, camera_pose_from_tip, render_depth
from .insertion import ContactMonitor, InsertionStage, Trail
from .lumen import ClassicalLumenDetector, Detection, LumenDetector, OnnxLumenDetector, make_detector, plan_path
from .navigation import NavigationConfig, navigate_target, run_navigation, run_study

__all__ = [
    "GridSDF",
    "PinholeCamera",
    "CameraPose",
    "DepthFrame",
    "MonocularDepth",
    "camera_pose_from_tip",
    "render_depth",
    "Trail",
    "InsertionStage",
    "ContactMonitor",
    "Detection",
    "LumenDetector",
    "ClassicalLumenDetector",
    "OnnxLumenDetector",
    "make_detector",
    "plan_path",
    "NavigationConfig",
    "navigate_target",
    "run_navigation",
    "run_study",
    "Airway",
    "Branch",
    "Target",
    "Level",
    "LEVELS",
    "BRANCH_TABLE",
    "TARGET_NAMES",
    "DEFAULT_SCALE",
    "export_phantom",
    "PhantomConfig",
    "make_airway",
    "scale_for_robot",
    "round_cone_sd",
    "level_of",
    "load_phantom",
    "save_phantom",
    "plot_airway",
]
