"""``cwbc broncho``: the bronchoscopy application (see :mod:`cwbc.broncho`)."""

from __future__ import annotations

import click

from cwbc.plant import PLANT_KINDS

from .common import cluster_option, jobs_option, load_robot, progress_bar, quiet_option, robot_option, trial_backend


@click.group("broncho")
def broncho() -> None:
    """Bronchoscopy application: the airway phantom, navigation trials (joystick vs assisted), the study."""


@broncho.command("phantom")
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=None,
    help="Seed of the randomized tree (default: the nominal literature tree).",
)
@click.option(
    "--scale",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Phantom / human length ratio (default 5.0: the paper's 17 mm robot enters segmental bronchi).",
)
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder for phantom.json and phantom.png."
)
def phantom_cmd(seed: int | None, scale: float | None, out_dir: str) -> None:
    """Write a procedural bronchial-tree phantom: DIR/phantom.json (branches with centreline
    points and radii, the 18 segmental targets, the scale; metres) and DIR/phantom.png.

    \b
    Examples:
      cwbc broncho phantom --out results/phantom
      cwbc broncho phantom --seed 3 --out results/phantom-3
      cwbc broncho phantom --seed 3 --scale 4 --out results/phantom-small
    """
    from cwbc.broncho.airway import PhantomConfig, export_phantom

    try:
        cfg = PhantomConfig() if scale is None else PhantomConfig(scale=scale)
        paths = export_phantom(out_dir, seed=seed, config=cfg)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {paths['json']} and {paths['png']}")


def _phantom(phantom_path: str | None, seed: int | None):
    from cwbc.broncho.airway import load_phantom, make_airway

    try:
        if phantom_path is not None:
            return load_phantom(phantom_path), {"file": str(phantom_path)}
        return make_airway(seed), {"seed": seed, "nominal": seed is None}
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--phantom") from None


def _nav_options(f):
    f = click.option(
        "--targets",
        default="all",
        show_default=True,
        help="'all' (the 18 segmental targets), 'calibration' (the trachea, main and lobar bronchi, where the operator model is calibrated) or comma-separated target or branch names, e.g. RB1,LB6,RUL.",
    )(f)
    f = click.option(
        "--seed",
        type=click.IntRange(min=0),
        default=0,
        show_default=True,
        help="Seed of the trials (operator noise, depth-estimate scale, MPPI).",
    )(f)
    f = click.option(
        "--phantom-seed",
        type=click.IntRange(min=0),
        default=None,
        help="Randomize the phantom with this seed (default: the nominal literature tree).",
    )(f)
    f = click.option(
        "--phantom",
        "phantom_path",
        type=click.Path(dir_okay=False, exists=True),
        default=None,
        help="Use this phantom.json instead of building one.",
    )(f)
    f = jobs_option(f)
    f = cluster_option(f)
    f = click.option(
        "--time-limit",
        type=click.FloatRange(min=0, min_open=True),
        default=None,
        help="Simulated seconds before a trial fails (default 100).",
    )(f)
    f = click.option("--samples", type=click.IntRange(min=2), default=None, help="MPPI samples (default 500).")(f)
    f = click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Result folder.")(f)
    f = click.option(
        "--plant",
        type=click.Choice(PLANT_KINDS),
        default="nominal",
        show_default=True,
        help="The robot's true body: the kinematic model (the controller's own) or the Cosserat rod "
        "(material, tendon coupling and gravity of the robot description; the patient supine).",
    )(f)
    f = click.option(
        "--wall",
        type=click.Choice(("rigid", "compliant")),
        default="rigid",
        show_default=True,
        help="The wall: rigid (a step that pushes the body 1 mm into it is not taken) or compliant (the body "
        "is a Cosserat rod the true airway pushes back, so it deflects along the wall; penetration is measured, "
        "not capped; slower: one contact solve per body evaluation).",
    )(f)
    f = click.option(
        "--no-shape-feedback",
        is_flag=True,
        help="Assisted mode: do not correct the model with the measured shape (matters with --plant cosserat).",
    )(f)
    f = click.option(
        "--model",
        "model_path",
        type=click.Path(exists=True, file_okay=False),
        default=None,
        help="Assisted mode: a trained residual model folder (cwbc train-residual --out DIR) the controller "
        "plans with instead of the kinematic model.",
    )(f)
    f = click.option(
        "--no-safety-filter",
        is_flag=True,
        help="Assisted mode: send the MPPI's command without the safety filter (an ablation).",
    )(f)
    f = click.option(
        "--registration-error",
        "registration_error_mm",
        metavar="MM",
        type=click.FloatRange(min=0),
        default=0.0,
        show_default=True,
        help="Misregister the CT roadmap (what the assisted controller, the safety filter and the route guide use) by "
        "a random rigid transform with this target registration error (RMS displacement of the centreline points, "
        "mm; drawn from the trial's seeds); the true airway judges contacts, clearance and reaching.",
    )(f)
    f = click.option(
        "--reregister",
        is_flag=True,
        help="Assisted mode: estimate the roadmap's offset from the patient near the tip from the camera (the "
        "openings seen against those the roadmap predicts) and move the roadmap's wall and route back by it.",
    )(f)
    f = click.option(
        "--barrier-follow",
        "barrier_follow_mm",
        metavar="MM",
        type=click.FloatRange(min=0),
        default=None,
        help="Assisted mode: where the body has less room than the MPPI's wall barrier keeps (2 mm), lower the "
        "barrier's clearance to the room the body has now less MM, every step, never below the safety filter's "
        "margin, so that the references still rank the samples (default: off; NavigationConfig.barrier_follow).",
    )(f)
    f = click.option(
        "--joystick-lost-time",
        "lost_time",
        metavar="S",
        type=click.FloatRange(min=0),
        default=None,
        help="Joystick mode: with no opening toward the route in view for S seconds the operator pulls back "
        "(JoystickParams.lost_time; default: never, they creep on). Calibrated at 2 on the compliant wall.",
    )(f)
    f = quiet_option(f)
    return f


def _ensemble_option(f):
    return click.option(
        "--ensemble",
        type=click.IntRange(min=1),
        default=1,
        show_default=True,
        help="Run each target as N copies: copy 0 the plain trial, copies 1..N-1 the same seed from an initial "
        "actuation 1e-9 m away (a per-copy random direction); reports per target the fraction reached and the "
        "spread of time, clearance and contacts.",
    )(f)


def _config(
    *,
    time_limit=None,
    samples=None,
    plant="nominal",
    no_shape_feedback=False,
    no_safety_filter=False,
    wall="rigid",
    registration_error_mm=0.0,
    reregister=False,
    barrier_follow_mm=None,
    lost_time=None,
):
    from cwbc.broncho.navigation import JoystickParams, NavigationConfig

    kw = {"registration_error": 1e-3 * float(registration_error_mm), "reregistration": bool(reregister)}
    if barrier_follow_mm is not None:
        kw["barrier_follow"] = 1e-3 * float(barrier_follow_mm)
    if time_limit is not None:
        kw["time_limit"] = time_limit
    if samples is not None:
        kw["samples"] = samples
    kw["plant"] = plant
    kw["wall"] = wall
    kw["shape_feedback"] = not no_shape_feedback
    if no_safety_filter:
        kw["shield_margin"] = None
    try:
        if lost_time is not None:
            kw["joystick"] = JoystickParams(lost_time=lost_time)
        return NavigationConfig(**kw)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None


def _detector(kind: str, model: str | None):
    from cwbc.broncho.lumen import make_detector

    try:
        return (
            None if kind == "classical" and model is None else make_detector(kind, **({"path": model} if model else {}))
        )
    except (ValueError, ImportError, FileNotFoundError) as exc:
        raise click.BadParameter(str(exc), param_hint="--detector") from None


@broncho.command("navigate")
@click.option(
    "--mode",
    type=click.Choice(["assisted", "joystick", "assisted-tip"]),
    default="assisted",
    show_default=True,
    help="assisted: perception -> planned path -> whole-body MPPI (airway wall as obstacle) -> task manager; "
    "joystick: a human operator model steering the tip only; assisted-tip: the assisted pipeline with the "
    "tip-only MPPI (no shape term, no obstacle; an ablation).",
)
@click.option(
    "--task",
    type=click.Choice(["balanced", "clearance", "advance"]),
    default="balanced",
    show_default=True,
    help="Task-manager mode of the assisted navigation (wall clearance vs direct advancement).",
)
@click.option(
    "--detector",
    "detector_kind",
    type=click.Choice(["classical", "onnx"]),
    default="classical",
    show_default=True,
    help="Lumen detector: the classical depth-based one, or a trained ONNX model (--detector-model).",
)
@click.option("--detector-model", type=click.Path(dir_okay=False), default=None, help="ONNX file for --detector onnx.")
@click.option("--no-gif", is_flag=True, help="Skip the GIF of the first target's run.")
@_nav_options
@_ensemble_option
@robot_option
def navigate_cmd(
    ensemble,
    mode,
    task,
    detector_kind,
    detector_model,
    no_gif,
    targets,
    seed,
    phantom_seed,
    phantom_path,
    jobs,
    cluster,
    out_dir,
    model_path,
    quiet,
    robot_path,
    **settings,
):
    """Navigate the robot to the phantom's segmental targets and write DIR/summary.json (one record
    per target: reached, contact_episodes, wall_contacts, max_penetration_m, min_clearance_m, time_s,
    path_length_m, registration, ...), DIR/phantom.json,
    DIR/<target>.npz (t, q, base, backbone, body_radius, ...), DIR/paths.png, DIR/camera_frames.png
    and a GIF of the first target.

    \b
    Examples:
      cwbc broncho navigate --mode assisted --targets all --seed 0 --jobs 2 --out results/nav-assisted
      cwbc broncho navigate --mode joystick --targets all --seed 0 --jobs 2 --out results/nav-joystick
      cwbc broncho navigate --mode assisted --task clearance --targets RB1,LB6 --out results/nav-clear
      cwbc broncho navigate --mode assisted --targets all --cluster HEAD:6379 --out results/nav-assisted
      cwbc broncho navigate --mode assisted --plant cosserat --targets all --jobs 2 --out results/nav-cosserat
      cwbc broncho navigate --mode joystick --wall compliant --targets RB1 --out results/nav-compliant
      cwbc broncho navigate --mode joystick --wall compliant --joystick-lost-time 2 --targets calibration --out results/nav-fair
      cwbc broncho navigate --mode assisted --targets LB4,LB5 --seed 1 --ensemble 5 --jobs 2 --out results/nav-ens
      cwbc broncho navigate --mode assisted --registration-error 2 --targets all --jobs 2 --out results/nav-tre2
      cwbc broncho navigate --mode assisted-tip --targets all --jobs 2 --out results/nav-tip
    """
    from cwbc.broncho.navigation import run_navigation

    if mode == "joystick" and task != "balanced":
        raise click.BadParameter("the joystick mode has no task manager; leave --task at balanced", param_hint="--task")
    spec = load_robot(robot_path)
    airway, info = _phantom(phantom_path, phantom_seed)
    cfg = _config(**settings)  # the NavigationConfig options of _nav_options, by name
    det = _detector(detector_kind, detector_model)
    try:
        with trial_backend(jobs, cluster, f"they are in {out_dir}") as backend, progress_bar(not quiet) as progress:
            s = run_navigation(
                airway,
                spec,
                out_dir,
                mode=mode,
                task=task,
                targets=targets,
                seed=seed,
                config=cfg,
                jobs=backend,
                gif=not no_gif,
                detector=det,
                phantom_info=info,
                model=model_path,
                progress=progress,
                ensemble=ensemble,
            )
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    if ensemble > 1:
        from cwbc.broncho.navigation.ensemble import ensemble_console

        e = s["ensemble"]["totals"]
        click.echo(ensemble_console(s["ensemble"]["targets"]))
        click.echo(
            f"ensemble of {ensemble}: reached {e['reached_trials']}/{e['n_trials']} trials; targets reached per copy "
            f"{', '.join(map(str, e['reached_per_copy']))} of {e['n_targets']}; wrote {out_dir}/ensemble.md; copy 0:"
        )
    t = s["totals"]
    tm = t["time_s_mean_reached"]
    click.echo(
        f"{mode}{'/' + task if mode != 'joystick' else ''}: reached {t['reached']}/{t['n_targets']}, "
        f"contact episodes {t['contact_episodes_mean']:.2f} +- {t['contact_episodes_std']:.2f} per trial "
        f"(wall contacts {t['wall_contacts_mean']:.2f} +- {t['wall_contacts_std']:.2f}), "
        + (f"time {tm:.1f} s (reached), " if tm is not None else "time - (none reached), ")
        + f"min clearance {t['min_clearance_m'] * 1e3:.2f} mm, max penetration {t['max_penetration_m'] * 1e3:.2f} mm; "
        f"wrote {out_dir}/summary.json"
    )


@broncho.command("study")
@click.option(
    "--modes",
    metavar="LIST",
    default="joystick,assisted",
    show_default=True,
    help="Comma-separated modes to run: joystick (one run), assisted (its three tasks: balanced, clearance, "
    "advance), assisted-tip (the tip-only MPPI ablation, balanced task).",
)
@_nav_options
@_ensemble_option
@robot_option
def study_cmd(
    modes,
    ensemble,
    targets,
    seed,
    phantom_seed,
    phantom_path,
    jobs,
    cluster,
    out_dir,
    model_path,
    quiet,
    robot_path,
    **settings,
):
    """The paper's bronchoscopy table: joystick, assisted (balanced), assisted with the clearance
    task and with the advance task (and with --modes the tip-only ablation), on the same targets;
    writes DIR/<run>/ for each, DIR/study.md (our numbers beside the paper's), DIR/study.json and
    DIR/modes.png.

    \b
    Example:
      cwbc broncho study --targets all --seed 0 --jobs 2 --out results/broncho-study
      cwbc broncho study --plant cosserat --targets all --seed 0 --jobs 2 --out results/broncho-study-cosserat
      cwbc broncho study --targets all --seed 1 --ensemble 3 --jobs 2 --out results/broncho-study-ens
      cwbc broncho study --modes joystick,assisted,assisted-tip --registration-error 2 --jobs 2 --out results/study-tre2
    """
    from cwbc.broncho.navigation import run_study, study_runs

    try:
        runs = study_runs(modes)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--modes") from None
    spec = load_robot(robot_path)
    airway, info = _phantom(phantom_path, phantom_seed)
    cfg = _config(**settings)  # the NavigationConfig options of _nav_options, by name
    kept = f"the finished runs are in {out_dir}/<run>/ (rebuild the table with `cwbc broncho table`)"
    try:
        with trial_backend(jobs, cluster, kept) as backend, progress_bar(not quiet) as progress:
            study = run_study(
                airway,
                spec,
                out_dir,
                targets=targets,
                seed=seed,
                config=cfg,
                jobs=backend,
                phantom_info=info,
                model=model_path,
                progress=progress,
                ensemble=ensemble,
                runs=runs,
            )
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(study["table"])


@broncho.command("table")
@click.argument("study_dir", type=click.Path(file_okay=False, exists=True))
def table_cmd(study_dir):
    """Rebuild STUDY_DIR/study.md, study.json and modes.png from the summary.json of the run folders
    in it (joystick, assisted-balanced, assisted-clearance, assisted-advance, assisted-tip-balanced), e.g. after
    re-running one of them with `cwbc broncho navigate --out STUDY_DIR/<run>`.
    """
    from cwbc.broncho.navigation import study_from_dirs

    try:
        study = study_from_dirs(study_dir)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(study["table"])
