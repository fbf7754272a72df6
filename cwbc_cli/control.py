"""``cwbc control``: live tele-operated shape tracking with the task manager (see
:mod:`cwbc.teleop`)."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import click
from rich.console import Console
from rich.table import Table

from cwbc.control import MPPI, CostWeights, ModeSettings, MPPIConfig, TaskManager
from cwbc.plant import PLANT_KINDS, PlantFactory
from cwbc.teleop import (
    JsonLinesOperator,
    KeyboardOperator,
    LiveConfig,
    LiveView,
    ScriptOperator,
    TextDisplay,
    motion_report,
    run_control,
    run_control_on_robot,
)

from .common import baud_option, load_robot, robot_option, seed_option


def _sigterm_as_interrupt() -> None:
    def handler(signum, frame):  # pragma: no cover - exercised through subprocess tests
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _obstacle(text: str) -> tuple[tuple[float, float, float], float]:
    try:
        v = [float(p) for p in text.replace(" ", ",").split(",") if p]
    except ValueError:
        raise click.BadParameter(f"expected X,Y,Z,R in metres, got {text!r}", param_hint="--obstacle") from None
    if len(v) != 4 or v[3] <= 0:
        raise click.BadParameter(f"expected X,Y,Z,R (metres, R > 0), got {text!r}", param_hint="--obstacle")
    return (v[0], v[1], v[2]), v[3]


@click.command("control")
@click.option(
    "--plant",
    "plant_name",
    default="nominal",
    show_default=True,
    help="nominal, cosserat, or robot:PORT (a robot or `cwbc emulate-robot` on a device path / pyserial URL).",
)
@click.option(
    "--operator",
    "operator_name",
    default="keyboard",
    show_default=True,
    help="keyboard (interactive terminal), stdin (JSON lines), or script (with --script FILE; also script:FILE).",
)
@click.option(
    "--script",
    "script_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Command script for --operator script: 'TIME COMMAND' per line.",
)
@click.option(
    "--mode",
    "mode",
    default="balanced",
    show_default=True,
    help="Modes active from the start: balanced, clearance, advance (comma-separated).",
)
@robot_option
@click.option(
    "--duration",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Session length, s (default: until q / quit; scripts: 2 s after their last command).",
)
@click.option(
    "--rate",
    "rate_hz",
    type=click.FloatRange(min=0, min_open=True),
    default=20.0,
    show_default=True,
    help="Control rate, Hz.",
)
@click.option(
    "--no-realtime",
    is_flag=True,
    help="Run as fast as possible (scripts on simulated plants), not at the control rate.",
)
@click.option(
    "--obstacle", "obstacles", multiple=True, metavar="X,Y,Z,R", help="A static sphere obstacle (m); repeatable."
)
@click.option(
    "--virtual-speed",
    type=click.FloatRange(min=0, min_open=True),
    default=0.02,
    show_default=True,
    help="Speed of the virtual robot's actuation toward its target, m/s.",
)
@click.option(
    "--rate-limit",
    type=click.FloatRange(min=0, min_open=True),
    default=0.05,
    show_default=True,
    help="Largest actuation speed of any entry, m/s (the task manager never exceeds it).",
)
@click.option(
    "--lag-ms", type=click.FloatRange(min=0, min_open=True), default=None, help="Actuator lag of a simulated plant, ms."
)
@seed_option("Controller seed.")
@click.option("--samples", type=click.IntRange(min=2), default=1000, show_default=True, help="MPPI samples.")
@baud_option("Baud rate for robot:PORT.")
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Log file (JSON lines; default runs/control-<time>.jsonl); `cwbc replay LOG` plays it back.",
)
@click.option("--quiet", is_flag=True, help="No live text display.")
@click.option("--view", is_flag=True, help="Also a live 3D view of both robots (needs a display).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary (and the per-motion report) as JSON.")
def control_cmd(
    plant_name,
    operator_name,
    script_path,
    mode,
    robot_path,
    duration,
    rate_hz,
    no_realtime,
    obstacles,
    virtual_speed,
    rate_limit,
    lag_ms,
    seed,
    samples,
    baud,
    log_path,
    quiet,
    view,
    as_json,
):
    """Tele-operate: drive a virtual robot, the controlled robot tracks its tip and backbone.

    The controller (whole-body MPPI) sees only the virtual robot's present shape; the task
    manager changes its weights and bounds while it runs (modes clearance, advance,
    directional, segment-free, segment-stiff, balanced), never moving any actuation faster
    than --rate-limit nor outside the robot's limits.  Every change is logged with its time.

    \b
    Keyboard: 1-9 select a segment, w/s a/d bend (c1, c2), r/f extend (dL), h home,
    c clearance, v advance, X/Y/Z directional along x/y/z, F/S segment-free/-stiff for the
    selected segment, b balanced, q quit.
    Script lines: TIME COMMAND, e.g. "0.5 jog 1 c1 +12", "4.0 enable clearance",
    "6.0 mode balanced", "7.0 set w_tip=200", "8.0 enable directional 1 0 0".
    stdin: JSON lines, e.g. {"cmd": "enable", "mode": "clearance"} or {"text": "jog 2 c2 -3"}.

    \b
    Examples:
      cwbc control                                   # keyboard, nominal plant, live display
      cwbc control --plant cosserat --lag-ms 30 --mode clearance --obstacle 0.045,0,0.1,0.01
      cwbc control --operator script --script examples/teleop_modes.txt --obstacle 0.045,0,0.10,0.01 \\
                   --virtual-speed 0.2 --no-realtime --log runs/modes.jsonl
      echo '{"cmd": "jog", "segment": 1, "axis": "c1", "steps": 8}' | cwbc control --operator stdin --duration 3
      cwbc emulate-robot --link pty &   cwbc control --plant robot:/dev/pts/5
      cwbc replay runs/modes.jsonl
    """
    spec = load_robot(robot_path)
    dt = 1.0 / rate_hz
    if operator_name.startswith("script:"):
        script_path = operator_name.split(":", 1)[1]
        operator_name = "script"
    if operator_name not in ("keyboard", "stdin", "script"):
        raise click.BadParameter("choose keyboard, stdin or script (with --script FILE)", param_hint="--operator")
    if operator_name == "script" and script_path is None:
        raise click.UsageError("--operator script needs --script FILE")
    if operator_name != "script" and script_path is not None:
        raise click.UsageError("--script is only for --operator script")
    robot_port = None
    if plant_name.startswith("robot:"):
        robot_port = plant_name.split(":", 1)[1]
        if not robot_port:
            raise click.BadParameter("robot:PORT needs a port, e.g. robot:/dev/ttyACM0", param_hint="--plant")
        if lag_ms is not None:
            raise click.UsageError("--lag-ms is for simulated plants")
        if no_realtime:
            raise click.UsageError("a real robot runs in real time; drop --no-realtime")
    elif plant_name not in PLANT_KINDS:
        raise click.BadParameter("choose nominal, cosserat or robot:PORT", param_hint="--plant")
    modes = [m for m in mode.split(",") if m and m != "balanced"]
    try:
        config = LiveConfig(
            dt=dt,
            duration=duration,
            realtime=not no_realtime,
            obstacles=tuple(_obstacle(o) for o in obstacles),
            virtual_speed=virtual_speed,
        )
        manager = TaskManager(spec, CostWeights(), ModeSettings(rate_limit=rate_limit), dt=dt, modes=modes)
        controller = MPPI(spec, MPPIConfig(seed=seed, dt=dt, samples=samples), CostWeights())
        display = [] if quiet else [TextDisplay(sys.stdout)]
        if view:
            display.append(LiveView(config.obstacles))
        if operator_name == "script":  # the keyboard operator takes the terminal: create it last
            operator = ScriptOperator(script_path)
        elif operator_name == "stdin":
            operator = JsonLinesOperator(sys.stdin, quit_on_eof=duration is None)
        else:
            operator = KeyboardOperator(n_segments=spec.n_segments)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if log_path is None:
        log_path = Path("runs") / f"control-{time.strftime('%Y%m%d-%H%M%S')}.jsonl"
    _sigterm_as_interrupt()
    try:
        if robot_port is not None:
            res = run_control_on_robot(
                robot_port, spec, operator, controller, manager, config, log_path, display, baud=baud
            )
        else:
            plant = PlantFactory(plant_name, None if lag_ms is None else lag_ms / 1e3)(spec)
            res = run_control(spec, plant, operator, controller, manager, config, log_path, display, plant_name)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        close = getattr(operator, "close", None)
        if close is not None:
            close()
    report = motion_report(res.arrays, res.changes) if res.arrays.get("t") is not None and res.arrays["t"].size else []
    s = res.stats
    if as_json:
        click.echo(json.dumps({"summary": s, "motions": report, "log": str(log_path)}, indent=2, default=str))
    else:
        _print(s, report, log_path)
    sys.exit(res.exit_code)


def _print(s: dict, report: list, log_path) -> None:
    console = Console(width=max(Console().width, 110))

    def mm(key):
        v = s.get(key)
        return "-" if v is None else f"{v * 1e3:.2f}"

    console.print(
        f"stop: {s.get('stop_reason')}; {s.get('cycles', 0)} cycles at {s.get('loop_rate_hz') or 0:.1f} Hz; "
        f"final tip {mm('final_tip_error_m')} mm, shape {mm('final_shape_error_m')} mm; mean tip {mm('tip_mean_m')} mm, "
        f"shape {mm('shape_mean_m')} mm; largest step {mm('max_command_step_m')} mm (limit {mm('rate_limit_per_step_m')}); "
        f"commands outside limits: {s.get('commands_outside_limits', 0)}; changes {s.get('changes', 0)} "
        f"({s.get('rejected', 0)} rejected)"
        + (f"; min clearance {mm('min_clearance_m')} mm" if "min_clearance_m" in s else "")
    )
    if report:
        t = Table(title="motions of the virtual robot (time to target: tip error stays <= 1 mm)")
        for c in ("t (s)", "commands", "modes", "time to target (s)", "max tip err (mm)", "max shape err (mm)"):
            t.add_column(c)
        has_clr = "min_clearance_m" in report[0]
        if has_clr:
            t.add_column("min clearance (mm)")
        for r in report:
            row = [
                f"{r['t_s']:.2f}",
                "; ".join(r["commands"]),
                r["modes"],
                "never" if r["time_to_target_s"] is None else f"{r['time_to_target_s']:.2f}",
                f"{r['tip_error_max_m'] * 1e3:.1f}",
                f"{r['shape_error_max_m'] * 1e3:.1f}",
            ]
            if has_clr:
                row.append(f"{r['min_clearance_m'] * 1e3:.1f}")
            t.add_row(*row)
        console.print(t)
    console.print(f"log: {log_path}  (cwbc replay {log_path})")
