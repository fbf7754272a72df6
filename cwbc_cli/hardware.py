"""``cwbc run-robot``, ``cwbc collect-dataset``, ``cwbc emulate-robot`` and ``cwbc replay`` (see
:mod:`cwbc.hardware` and :mod:`cwbc.teleop.replay`)."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import click

from cwbc.hardware.collect import CollectConfig, collect_on_port
from cwbc.hardware.emulator import EmulatorConfig, RobotEmulator
from cwbc.hardware.runner import RunConfig, make_run_reference, run_session
from cwbc.plant import PLANT_KINDS
from cwbc.references import TRACKING_KINDS
from cwbc.sim.teleop_report import replay_control
from cwbc.teleop.replay import CONTROL_LOG_KIND, log_kind, replay

from .common import baud_option, load_robot, progress_bar, quiet_option, robot_option, seed_option

_SCENARIOS = TRACKING_KINDS


def _sigterm_as_interrupt() -> None:
    def handler(signum, frame):  # pragma: no cover - exercised through subprocess tests
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _ms(d: dict, key: str) -> str:
    v = d.get(key) or {}
    if not v.get("n"):
        return "-"
    return f"{v['median']:.2f} / {v['p95']:.2f} / {v['max']:.2f}"


_stale_option = click.option(
    "--stale-ms",
    type=click.FloatRange(min=0, min_open=True),
    default=200.0,
    show_default=True,
    help="STOP when no STATE arrived for this long, or STATE frames arrive this much later than the link's usual transit.",
)


@click.command("run-robot")
@click.option(
    "--port",
    required=True,
    help="Device path (/dev/ttyACM0, /dev/pts/N) or pyserial URL (socket://127.0.0.1:5555, loop://).",
)
@baud_option("Baud rate (ignored by ptys, sockets and USB CDC).")
@robot_option
@click.option(
    "--scenario",
    type=click.Choice(_SCENARIOS),
    default=None,
    help="Paper reference to track (default circle unless --reference).",
)
@click.option(
    "--reference",
    "reference_path",
    type=click.Path(dir_okay=False, exists=True),
    default=None,
    help="CSV reference t,x,y,z (s, m) instead of --scenario.",
)
@seed_option("Seed of the reference's random parameters.")
@click.option(
    "--controller",
    "controller_name",
    default="mppi",
    show_default=True,
    help=(
        "mppi, mpc, mppi+mpc, mpc<-mppi, pd, tip-mppi, hold, or python:MODULE:FACTORY "
        "(FACTORY(spec, dt) -> a cwbc.control.Controller)."
    ),
)
@click.option(
    "--controller-option",
    "controller_opts",
    multiple=True,
    metavar="KEY=VALUE",
    help="Controller config field, e.g. samples=1000 (JSON value); repeatable.",
)
@click.option(
    "--rate",
    "rate_hz",
    type=click.FloatRange(min=0, min_open=True),
    default=100.0,
    show_default=True,
    help="Control rate, Hz.",
)
@click.option(
    "--duration",
    "duration_s",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Run length, s (default: the reference's).",
)
@_stale_option
@click.option(
    "--max-rate",
    type=click.FloatRange(min=0, min_open=True),
    default=0.05,
    show_default=True,
    help="Rate limit of every actuation entry, m/s.",
)
@click.option(
    "--strict-limits",
    is_flag=True,
    help="Treat controller output outside the limits as unsafe (STOP) instead of clipping it.",
)
@click.option(
    "--shape-reference",
    "shape_reference_path",
    type=click.Path(dir_okay=False, exists=True),
    default=None,
    help=(
        "CSV x,y,z (m): a whole-body shape to hold, one row per backbone point (base excluded, tip last, "
        "points_per_segment per segment). Without --scenario/--reference its tip is held for --duration."
    ),
)
@click.option(
    "--model",
    "model_path",
    type=click.Path(exists=True),
    default=None,
    help="Plan with the learned hybrid model of this `cwbc train-residual --out` folder (mppi only).",
)
@click.option(
    "--shape-feedback",
    is_flag=True,
    help=(
        "Whole-shape feedback: every measured SHAPE point corrects the model the controller plans with "
        "(mppi; refused without SHAPE frames)."
    ),
)
@click.option(
    "--tip-feedback",
    is_flag=True,
    help="Tip-only correction: shift the reference by the measured tip offset (any controller).",
)
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Log file (JSON lines; default runs/run-robot-<time>.jsonl).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def run_robot_cmd(
    port,
    baud,
    robot_path,
    scenario,
    reference_path,
    seed,
    controller_name,
    controller_opts,
    rate_hz,
    duration_s,
    stale_ms,
    max_rate,
    strict_limits,
    shape_reference_path,
    model_path,
    shape_feedback,
    tip_feedback,
    log_path,
    as_json,
):
    """Drive a robot (or the emulator) over wire protocol v1 in closed loop.

    Handshake (HELLO; refused if the actuator count differs from --robot), RESET, then every
    cycle: newest STATE -> controller -> clip to the limits and the rate limit -> SET.  STOP is
    sent at the end, and at once on stale telemetry, NAK, FAULT, a non-finite controller
    output or Ctrl-C.  Every frame goes to the log; `cwbc replay LOG` makes figures.

    \b
    Exit status: 0 completed, 3 handshake refused, 4 stale telemetry, 5 NAK, 6 FAULT,
    7 unsafe controller output, 8 link error, 9 controller error, 10 loop stalled,
    130 interrupted.

    \b
    Examples:
      cwbc emulate-robot --link pty            # prints: PORT /dev/pts/5
      cwbc run-robot --port /dev/pts/5 --scenario circle --duration 10
      cwbc run-robot --port socket://127.0.0.1:5555 --reference path.csv --log run.jsonl
      cwbc run-robot --port /dev/pts/5 --model model/ --shape-reference shape.csv --shape-feedback --duration 10
      cwbc replay run.jsonl
    """
    spec = load_robot(robot_path)
    if scenario is None and reference_path is None and shape_reference_path is None:
        scenario = "circle"
    if shape_reference_path is not None and scenario is None and reference_path is None and duration_s is None:
        raise click.BadParameter(
            "holding a shape reference without a tip trajectory needs --duration", param_hint="--duration"
        )
    if scenario is not None and reference_path is not None:
        raise click.BadParameter("give --scenario or --reference, not both", param_hint="--reference")
    opts = {}
    for item in controller_opts:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint="--controller-option")
        try:
            opts[key] = json.loads(val)
        except json.JSONDecodeError:
            opts[key] = val
    try:
        reference = (
            None
            if scenario is None and reference_path is None
            else make_run_reference(scenario, reference_path, seed=seed, duration=duration_s)
        )
        config = RunConfig(
            rate_hz=rate_hz,
            duration_s=duration_s,
            stale_s=stale_ms / 1e3,
            max_rate=max_rate,
            strict_limits=strict_limits,
            shape_feedback=shape_feedback,
            tip_feedback=tip_feedback,
        )
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if log_path is None:
        log_path = Path("runs") / f"run-robot-{time.strftime('%Y%m%d-%H%M%S')}.jsonl"
    _sigterm_as_interrupt()
    try:
        res, summary_path = run_session(
            port,
            spec,
            controller_name,
            reference,
            config,
            baud=baud,
            log_path=log_path,
            controller_options=opts,
            model_path=model_path,
            shape_reference_path=shape_reference_path,
        )
    except ValueError as exc:  # a bad controller, model or shape file: nothing was sent
        raise click.UsageError(str(exc)) from None
    s = res.summary()
    if as_json:
        click.echo(json.dumps(s, indent=2, default=str))
    else:
        click.echo(
            f"robot {s.get('robot')} / firmware {s.get('firmware')}: {s['cycles']} cycles in {s.get('elapsed_s', 0):.2f} s"
        )
        click.echo(
            f"  loop rate        {s.get('loop_rate_hz', 0):.1f} Hz (target {rate_hz:g}), overruns {s.get('overruns', 0)}"
        )
        click.echo(f"  controller ms    {_ms(s, 'controller_ms')}   (median / p95 / max)")
        click.echo(f"  SET->ACK ms      {_ms(s, 'ack_rtt_ms')}")
        click.echo(f"  STATE->SET ms    {_ms(s, 'sense_to_set_ms')}")
        if "tip_rmse_mm" in s:
            ss = f", steady mean {s['tip_ss_mean_mm']:.3f} mm" if "tip_ss_mean_mm" in s else ""
            click.echo(
                f"  tip error        RMSE {s['tip_rmse_mm']:.2f} mm, mean {s['tip_mean_mm']:.2f} mm{ss} "
                "(nominal model of the measured actuation)"
            )
        if "shape_tip_rmse_mm" in s:
            ss = f", steady mean {s['shape_tip_ss_mean_mm']:.3f} mm" if "shape_tip_ss_mean_mm" in s else ""
            click.echo(
                f"  measured tip     RMSE {s['shape_tip_rmse_mm']:.2f} mm, mean {s['shape_tip_mean_mm']:.2f} mm{ss} "
                f"({s['shape_frames']} SHAPE frames)"
            )
            click.echo(f"                   final {s['shape_tip_final_mm']:.3f} mm (the last SHAPE frame)")
        if "shape_err_mean_mm" in s:
            ss = f", steady mean {s['shape_err_ss_mean_mm']:.3f} mm" if "shape_err_ss_mean_mm" in s else ""
            click.echo(
                f"  shape error      mean {s['shape_err_mean_mm']:.3f} mm{ss}, final {s['shape_err_final_mm']:.3f} mm "
                "(mean over the measured backbone points)"
            )
        link = s.get("link", {})
        click.echo(
            f"  frames           sent {link.get('tx_frames', 0)}, received {link.get('rx_frames', 0)}, "
            f"bad {link.get('rx_bad', 0)}; guard {s.get('guard', {})}"
        )
        click.echo(f"  log              {log_path}" + (f" (summary {summary_path})" if summary_path else ""))
    if res.exit_code != 0:
        click.echo(f"cwbc run-robot: STOP sent -- {res.stop_reason}: {res.message}", err=True)
    else:
        click.echo("cwbc run-robot: completed; STOP sent (the robot holds until the next RESET)", err=True)
    sys.exit(res.exit_code)


@click.command("collect-dataset")
@click.option("--port", required=True, help="Device path or pyserial URL of the robot (as for run-robot).")
@click.option(
    "--duration",
    "duration_s",
    type=click.FloatRange(min=0, min_open=True),
    required=True,
    help="How long to collect, s.",
)
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Dataset file (.npz).")
@robot_option
@seed_option("Seed of the excitation.")
@click.option(
    "--max-rate",
    type=click.FloatRange(min=0, min_open=True),
    default=0.02,
    show_default=True,
    help="Largest speed of any actuation entry, m/s.",
)
@click.option(
    "--rate",
    "rate_hz",
    type=click.FloatRange(min=0, min_open=True),
    default=50.0,
    show_default=True,
    help="Setpoint rate, Hz.",
)
@click.option(
    "--margin",
    type=click.FloatRange(0, 0.45),
    default=0.05,
    show_default=True,
    help="Fraction of each actuator's range kept clear of either limit.",
)
@click.option(
    "--dwell",
    "dwell_s",
    type=click.FloatRange(min=0),
    default=0.4,
    show_default=True,
    help="Time at each waypoint, s.",
)
@click.option(
    "--settle",
    "settle_s",
    type=click.FloatRange(min=0),
    default=0.15,
    show_default=True,
    help="A SHAPE counts only after the measured actuation was steady this long, s.",
)
@click.option(
    "--steady-tol",
    type=click.FloatRange(min=0, min_open=True),
    default=5e-5,
    show_default=True,
    help="How steady, m (above the STATE noise).",
)
@_stale_option
@baud_option()
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Log file (JSON lines; default: OUT with .jsonl).",
)
@quiet_option
def collect_dataset_cmd(
    port,
    duration_s,
    out_path,
    robot_path,
    seed,
    max_rate,
    rate_hz,
    margin,
    dwell_s,
    settle_s,
    steady_tol,
    stale_ms,
    baud,
    log_path,
    quiet,
):
    """Record a backbone dataset on the robot through its shape sensor (SHAPE frames).

    Drives the robot through a smooth random excitation inside the limits (minus --margin) and
    the rate limit, dwelling at each waypoint; keeps each SHAPE frame taken once the measured
    actuation was steady for --settle s, paired with the STATE actuation at the same robot time.
    Writes the dataset `cwbc train-residual --data` reads.  Same safety host as run-robot
    (STOP on stale telemetry, NAK, FAULT, Ctrl-C; same exit codes); refuses to start when no
    SHAPE frame comes within 2 s or its point count does not fit --robot.  On Ctrl-C or a fault
    what was kept is written, marked incomplete (meta_json: complete false).

    \b
    Examples:
      cwbc emulate-robot --plant cosserat --shape-hz 30     # prints: PORT /dev/pts/5
      cwbc collect-dataset --port /dev/pts/5 --duration 120 --out robot.npz
      cwbc train-residual --data robot.npz --out model/
    """
    spec = load_robot(robot_path)
    try:
        cfg = CollectConfig(
            duration_s=duration_s,
            rate_hz=rate_hz,
            max_rate=max_rate,
            margin=margin,
            seed=seed,
            dwell_s=dwell_s,
            settle_s=settle_s,
            steady_tol=steady_tol,
            stale_s=stale_ms / 1e3,
        )
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    out = Path(out_path)
    log = Path(log_path) if log_path else out.with_suffix(".jsonl")
    _sigterm_as_interrupt()
    with progress_bar(not quiet) as progress:
        res = collect_on_port(port, spec, cfg, out, baud=baud, log_path=log, progress=progress)
    m = res.meta
    if m:
        dropped = ", ".join(f"{k} {v}" for k, v in m.get("dropped", {}).items())
        click.echo(
            f"robot {spec.name} / firmware {m.get('firmware')}: {m.get('kept', 0)} samples kept of "
            f"{m.get('shape_frames', 0)} SHAPE frames in {m.get('duration_s', 0):.1f} s (dropped: {dropped or '-'})"
        )
        cov = m.get("coverage", {})
        if cov and m.get("kept"):
            worst = min(cov, key=lambda k: cov[k]["span"])
            click.echo(f"  coverage         lowest span {cov[worst]['span']:.0%} of the range ({worst})")
    if res.path is not None:
        click.echo(f"  wrote            {res.path} ({'complete' if res.complete else 'INCOMPLETE'}); log {log}")
    else:
        click.echo(f"  nothing written  (no sample kept); log {log}")
    if res.exit_code != 0:
        click.echo(f"cwbc collect-dataset: STOP sent -- {res.stop_reason}: {res.message}", err=True)
    else:
        click.echo("cwbc collect-dataset: completed; STOP sent (the robot holds until the next RESET)", err=True)
    sys.exit(res.exit_code)


@click.command("emulate-robot")
@robot_option
@click.option(
    "--plant",
    type=click.Choice(PLANT_KINDS),
    default="nominal",
    show_default=True,
    help="Plant behind the protocol (cosserat: SHAPE from the Cosserat rod).",
)
@click.option("--link", default="pty", show_default=True, help="'pty' or socket://HOST:PORT (port 0: any free port).")
@click.option(
    "--drop",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Probability a frame (either direction) is lost.",
)
@click.option(
    "--corrupt",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Probability an outgoing frame is corrupted or truncated.",
)
@click.option(
    "--delay-ms", type=click.FloatRange(min=0), default=0.0, show_default=True, help="Delay of every outgoing frame."
)
@click.option(
    "--freeze-after",
    type=click.FloatRange(min=0),
    default=None,
    help="Go silent S seconds after the first valid frame (no telemetry, no answers).",
)
@click.option(
    "--fault-after",
    type=click.FloatRange(min=0),
    default=None,
    help="Raise FAULT,INJECTED S seconds after the first valid frame.",
)
@click.option(
    "--nak-after",
    type=click.FloatRange(min=0),
    default=None,
    help="NAK the first SET S seconds after the first valid frame.",
)
@click.option(
    "--n-actuators",
    type=click.IntRange(min=1),
    default=None,
    help="Advertise this actuator count in HELLO (default: the robot's).",
)
@click.option(
    "--telemetry-hz", type=click.FloatRange(min=0, min_open=True), default=200.0, show_default=True, help="STATE rate."
)
@click.option(
    "--shape-hz",
    type=click.FloatRange(min=0),
    default=0.0,
    show_default=True,
    help="SHAPE rate (0: none; cosserat: 20 by default).",
)
@click.option(
    "--points-per-segment",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="Backbone points per segment in each SHAPE frame.",
)
@click.option("--lag-ms", type=click.FloatRange(min=0), default=20.0, show_default=True, help="Actuator time constant.")
@click.option(
    "--noise",
    "noise_m",
    type=click.FloatRange(min=0),
    default=0.0,
    show_default=True,
    help="STATE noise standard deviation, m.",
)
@click.option("--watchdog-ms", type=click.FloatRange(min=0, min_open=True), default=250.0, show_default=True)
@click.option(
    "--wire-baud",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Model the wire time of the emulator's output at this baud rate.",
)
@seed_option("Seed of the fault injection and noise.")
@click.option(
    "--duration",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Exit after S seconds (default: run until Ctrl-C).",
)
def emulate_robot_cmd(
    robot_path,
    plant,
    link,
    drop,
    corrupt,
    delay_ms,
    freeze_after,
    fault_after,
    nak_after,
    n_actuators,
    telemetry_hz,
    shape_hz,
    points_per_segment,
    lag_ms,
    noise_m,
    watchdog_ms,
    wire_baud,
    seed,
    duration,
):
    """Emulate a robot speaking wire protocol v1 on a pseudo-terminal or TCP socket.

    The first line on stdout is `PORT <port>`: pass that to `cwbc run-robot --port`.
    Counters are printed on stderr at exit.

    \b
    Examples:
      cwbc emulate-robot --link pty
      cwbc emulate-robot --link socket://127.0.0.1:5555 --drop 0.01 --corrupt 0.01
      cwbc emulate-robot --freeze-after 3          # telemetry stops after 3 s
      cwbc emulate-robot --n-actuators 6           # wrong actuator count: host must refuse
    """
    spec = load_robot(robot_path)
    if plant == "cosserat" and shape_hz == 0:
        shape_hz = 20.0
    try:
        cfg = EmulatorConfig(
            plant=plant,
            telemetry_hz=telemetry_hz,
            shape_hz=shape_hz,
            points_per_segment=points_per_segment,
            lag_s=lag_ms / 1e3,
            noise_m=noise_m,
            watchdog_s=watchdog_ms / 1e3,
            drop=drop,
            corrupt=corrupt,
            delay_ms=delay_ms,
            freeze_after_s=freeze_after,
            fault_after_s=fault_after,
            nak_after_s=nak_after,
            n_actuators=n_actuators,
            wire_baud=wire_baud,
            seed=seed,
        )
        emu = RobotEmulator(spec, cfg, link=link)
    except (ValueError, OSError) as exc:
        raise click.UsageError(str(exc)) from None
    _sigterm_as_interrupt()

    def on_port(port):
        click.echo(f"PORT {port}")
        sys.stdout.flush()
        click.echo(
            f"cwbc emulate-robot: {spec.name} ({spec.nq} actuators, plant {plant}) on {port}; Ctrl-C to stop", err=True
        )

    counters = emu.serve(duration, on_port=on_port)
    click.echo(f"cwbc emulate-robot: counters {json.dumps(counters, sort_keys=True)}", err=True)


@click.command("replay")
@click.argument("log", type=click.Path(dir_okay=False, exists=True))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder for the figures (default LOG without suffix + '_replay').",
)
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
def replay_cmd(log, out_dir, as_json):
    """Figures and statistics from a `cwbc run-robot` log.

    Writes tip_error.png, tip_path.png, actuation.png, timing.png and replay.json.

    \b
    Examples:
      cwbc replay runs/run-robot-20260101-120000.jsonl
      cwbc replay run.jsonl --out figs/ --json
    """
    p = Path(log)
    out = Path(out_dir) if out_dir else p.with_name(p.stem + "_replay")
    try:
        stats = replay_control(p, out) if log_kind(p) == CONTROL_LOG_KIND else replay(p, out)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if as_json:
        click.echo(json.dumps(stats, indent=2, default=str))
    else:
        stop = stats.get("stop") or {}
        click.echo(
            f"{log}: {stats['cycles']} cycles, {stats.get('loop_rate_hz', 0):.1f} Hz, stop {stop.get('reason')}: {stop.get('message')}"
        )
        if "tip_rmse_mm" in stats:
            click.echo(
                f"  tip error RMSE {stats['tip_rmse_mm']:.2f} mm, mean {stats['tip_mean_mm']:.2f} mm, max {stats['tip_max_mm']:.2f} mm"
            )
        click.echo(
            f"  SETs outside limits: {stats.get('sets_outside_limits', 0)}; bad frames: {stats['bad_frames']}; "
            f"log complete: {stats['complete']}"
        )
        for f in stats["figures"]:
            click.echo(f"  wrote {f}")
