"""Tele-operation: an operator drives a virtual robot, the controlled robot tracks its shape.

* :mod:`.commands` -- the command language: text lines, JSON objects, keys -> commands;
* :mod:`.operators` -- where commands come from (script, random model, JSON lines, keyboard);
* :mod:`.virtual` -- the operator's virtual robot and its trajectory for simulated trials;
* :mod:`.complexity` -- command complexity ``C`` and efficiency ``eta`` of a tele-operation;
* :mod:`.session` -- the live loop behind ``cwbc control`` on a simulated plant, its log;
* :mod:`.on_robot` -- the same loop on a robot through the hardware host;
* :mod:`.display` -- the terminal panel and the live 3D view of a session;
* :mod:`.replay` -- reading the logs back (run-robot figures, control-log arrays).

Layers: teleop imports control, hardware, model, robot and :mod:`cwbc.references`;
:mod:`cwbc.sim` imports teleop (its ``teleop`` scenario, the figures of a control log), never
the reverse, and :mod:`cwbc.hardware` never imports teleop.

>>> from cwbc import RobotSpec
>>> from cwbc.teleop import ScriptOperator, virtual_trajectory
>>> spec = RobotSpec.default()
>>> op = ScriptOperator(text="0.0 jog 1 c1 +4\\n")
>>> traj = virtual_trajectory(spec, op.items, duration=1.0)
>>> round(float(traj.q[-1, 1]) * 1e3, 3)  # c1 of segment 1 moved 4 jog steps of 0.5 mm
2.0
"""

from .commands import KEYMAP, KeyState, command_from_json, key_command, parse_command, submit_text
from .complexity import COMPLEXITY_DEFINITION, ERROR_RESOLUTION, command_complexity, teleop_metrics
from .display import LiveView, TextDisplay
from .on_robot import run_control_on_robot
from .operators import (
    JsonLinesOperator,
    KeyboardOperator,
    Operator,
    RandomOperator,
    RandomOperatorModel,
    ScriptOperator,
    parse_script,
)
from .replay import CONTROL_LOG_KIND, RunLogData, load_control_log, load_log, log_kind, replay
from .session import LiveConfig, LiveResult, metrics_from_arrays, motion_report, run_control
from .virtual import VirtualRobot, VirtualTrajectory, virtual_trajectory

__all__ = [
    "KEYMAP",
    "KeyState",
    "command_from_json",
    "key_command",
    "parse_command",
    "submit_text",
    "COMPLEXITY_DEFINITION",
    "ERROR_RESOLUTION",
    "command_complexity",
    "teleop_metrics",
    "LiveView",
    "TextDisplay",
    "run_control_on_robot",
    "JsonLinesOperator",
    "KeyboardOperator",
    "Operator",
    "RandomOperator",
    "RandomOperatorModel",
    "ScriptOperator",
    "parse_script",
    "CONTROL_LOG_KIND",
    "RunLogData",
    "load_control_log",
    "load_log",
    "log_kind",
    "replay",
    "LiveConfig",
    "LiveResult",
    "metrics_from_arrays",
    "motion_report",
    "run_control",
    "VirtualRobot",
    "VirtualTrajectory",
    "virtual_trajectory",
]
