"""Many trials: one per target of a run (seeding, the parallel map, the result files, the
totals), and the study, the paper's bronchoscopy table over the modes and tasks (the table
itself: :mod:`~cwbc.broncho.navigation.table`)."""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ... import experiment
from ...control.interface import BackboneModel
from ...experiment import Backend, ProgressCallback
from ...io import save_npz_atomic, write_json_atomic, write_text_atomic
from ...robot import RobotSpec
from .. import figures as _figures
from ..airway import CALIBRATION_BRANCHES, TARGET_NAMES, Airway
from ..lumen import LumenDetector
from .config import NavigationConfig, check_mode_task, is_assisted, with_extension_limit
from .ensemble import (
    PERTURBATION_M,
    check_ensemble,
    contact_totals,
    ensemble_bars,
    ensemble_csv,
    ensemble_section,
    ensemble_targets,
    ensemble_totals,
    mean_std,
    perturbation,
)
from .episode import TargetResult, run_trial
from .plant import ShapeCorrectedModel
from .table import (
    ALL_RUNS,
    PAPER,
    STUDY_RUNS,
    TIP_RUN,
    _brief,
    _setup,
    paired,
    run_folder,
    study_runs,
    study_table,
)

__all__ = [
    "TARGET_INDEX",
    "PAPER",
    "STUDY_RUNS",
    "TIP_RUN",
    "ALL_RUNS",
    "study_runs",
    "trial_seeds",
    "copy_perturbation",
    "navigate_target",
    "summarize",
    "resolve_targets",
    "run_navigation",
    "paired",
    "study_table",
    "study_from_dirs",
    "run_study",
]

TARGET_INDEX = {n: i for i, n in enumerate(TARGET_NAMES)}


def target_index(target: str) -> int:
    """The number a target's random streams are drawn with: its index in :data:`TARGET_NAMES`,
    or for another name (a branch target such as ``RMB``) ``1000 +`` its CRC-32, so that two
    branch targets never share their streams."""
    if target in TARGET_INDEX:
        return TARGET_INDEX[target]
    return 1000 + zlib.crc32(target.encode())


def trial_seeds(seed: int, target: str) -> tuple[int, int, int]:
    """The random streams of one trial, (controller, camera, operator) seeds: three children of
    ``SeedSequence([seed, target_index(target)])`` (:func:`target_index`), so
    that a trial's result depends only on the run's seed and its target, not on the other
    targets, their order or the number of workers."""
    ss = np.random.SeedSequence([int(seed), target_index(target)])
    s_ctrl, s_cam, s_op = (int(c.generate_state(1)[0]) for c in ss.spawn(3))
    return s_ctrl, s_cam, s_op


def copy_perturbation(seed: int, target: str, copy: int, nq: int) -> np.ndarray:
    """The change of the initial actuation of copy ``copy`` of a trial in an ensemble (shape
    (nq,), metres; see :mod:`~cwbc.broncho.navigation.ensemble`): zero for copy 0, else a random
    direction of norm :data:`~cwbc.broncho.navigation.ensemble.PERTURBATION_M` drawn from child
    ``2 + copy`` of the ``SeedSequence([seed, index of target])`` whose children 0-2 are the
    trial's own streams (:func:`trial_seeds`): the copies differ only in where they start."""
    copy = int(copy)
    if copy < 0:
        raise ValueError(f"copy must be an integer >= 0, got {copy}")
    if copy == 0:
        return np.zeros(int(nq))
    ss = np.random.SeedSequence([int(seed), target_index(target)])
    return perturbation(ss.spawn(3 + copy)[-1], nq)


def navigate_target(
    airway: Airway,
    spec: RobotSpec,
    target: str,
    mode: str = "assisted",
    task: str = "balanced",
    config: NavigationConfig | None = None,
    seed: int = 0,
    detector: LumenDetector | None = None,
    keep_frames: bool = False,
    model: BackboneModel | str | os.PathLike[str] | None = None,
    copy: int = 0,
) -> TargetResult:
    """Drive the robot from the trachea entrance to ``target``; see :mod:`cwbc.broncho.navigation`.

    One trial of :func:`~cwbc.broncho.navigation.episode.run_trial` (which describes
    ``detector``, ``keep_frames`` and ``model``) with its random streams drawn from ``seed`` and
    the target (:func:`trial_seeds`).  copy : an ensemble's copy (0: the plain trial; ``j > 0``:
    the same trial from the initial actuation moved by :func:`copy_perturbation`; its record
    then has ``copy`` and its log ``q0_perturbation``)."""
    delta = copy_perturbation(seed, target, copy, spec.nq) if copy != 0 else None
    r = run_trial(
        airway,
        spec,
        target,
        mode,
        task,
        config,
        trial_seeds(seed, target),
        detector=detector,
        keep_frames=keep_frames,
        model=model,
        q0=None if delta is None else spec.zero() + delta,
    )
    if delta is not None:
        r.record["copy"] = int(copy)
        r.log["q0_perturbation"] = delta
    return r


# ------------------------------------------------------------------------------ many trials
def _one(
    airway: Airway,
    spec: RobotSpec,
    target: str,
    mode: str,
    task: str,
    config: NavigationConfig,
    seed: int,
    keep_frames: bool,
    detector: LumenDetector | None,
    model: BackboneModel | str | os.PathLike[str] | None = None,
    copy: int = 0,
) -> TargetResult:
    kw: dict[str, Any] = {"detector": detector, "keep_frames": keep_frames, "model": model, "copy": copy}
    if model is not None and is_assisted(mode):
        from ...learn.threads import torch_threads

        with torch_threads(1):  # one trial per core; the small networks run fastest on one thread
            return navigate_target(airway, spec, target, mode, task, config, seed, **kw)
    return navigate_target(airway, spec, target, mode, task, config, seed, **kw)


def _describe(r: TargetResult) -> str:
    rec = r.record
    name = rec["name"] + (f" copy {rec['copy']}" if rec.get("copy") else "")
    return (
        f"{name}: {'reached' if rec['reached'] else 'NOT reached'}, {rec['contact_episodes']} contact episodes "
        f"({rec['wall_contacts']} contacts), {rec['time_s']:.1f} s"
    )


def summarize(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Totals over the trials: targets reached, contact episodes and wall contacts per trial
    (mean, std over all trials), time (mean, std over the reached ones), the smallest clearance
    and the deepest penetration.  Records without ``contact_episodes`` / ``max_penetration_m``
    (written before they were measured) give None for those."""
    pens = [r["max_penetration_m"] for r in records if "max_penetration_m" in r]
    times = [r["time_s"] for r in records if r["reached"]]
    tm, tsd = mean_std(times)
    return {
        "n_targets": len(records),
        "reached": int(sum(bool(r["reached"]) for r in records)),
        **contact_totals(records),
        "max_penetration_m": float(max(pens)) if pens and len(pens) == len(records) else None,
        "time_s_mean_reached": tm,
        "time_s_std_reached": tsd,
        "path_length_m_mean": mean_std([r["path_length_m"] for r in records])[0],
        "min_clearance_m": float(min(r["min_clearance_m"] for r in records)) if records else None,
    }


def resolve_targets(airway: Airway, targets: str | Sequence[str]) -> list[str]:
    """``"all"`` (the segmental targets), ``"calibration"`` (the trachea, main and lobar bronchi,
    :data:`~cwbc.broncho.airway.CALIBRATION_BRANCHES`, as branch targets) or names of targets or
    branches (a sequence, or one comma-separated string) -> names, checked."""
    if isinstance(targets, str):
        names = [t.strip() for t in targets.split(",") if t.strip()]
    else:
        names = [str(t) for t in targets]
    if names == ["all"]:
        return [t.name for t in airway.targets]
    if names == ["calibration"]:
        return [b for b in CALIBRATION_BRANCHES if b in airway.names]
    if not names:
        raise ValueError("targets must be 'all', 'calibration' or a list of target or branch names")
    known = {t.name for t in airway.targets} | set(airway.names)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(
            f"unknown targets {bad}; accepted: 'all', 'calibration', a target "
            f"({', '.join(t.name for t in airway.targets)}) or a branch name"
        )
    return names


@dataclass
class _Run:
    """One (mode, task) run planned: its target names, copies per target and its trial tasks
    (argument tuples of :func:`_one`), and what its summary records."""

    mode: str
    task: str
    names: list[str]
    copies: int
    tasks: list[tuple[Any, ...]]
    config: NavigationConfig
    model: str | None
    label: str


def _plan(
    airway: Airway,
    spec: RobotSpec,
    mode: str,
    task: str,
    targets: str | Sequence[str],
    seed: int,
    config: NavigationConfig | None,
    figures: bool,
    detector: LumenDetector | None,
    model: str | os.PathLike[str] | None,
    ensemble: int,
) -> _Run:
    """Check a run's settings and lay out its trials: every copy of every target, target by target."""
    cfg = NavigationConfig() if config is None else config
    check_mode_task(mode, task)
    if not is_assisted(mode) and task != "balanced":
        raise ValueError("the joystick mode has no task manager: task must be 'balanced'")
    n = check_ensemble(ensemble)
    names = resolve_targets(airway, targets)
    if model is not None:
        from ...learn import load_cached

        model = str(model)
        ShapeCorrectedModel(with_extension_limit(spec, cfg.extension_limit), load_cached(model))  # fail early
    tasks = [
        (airway, spec, name, mode, task, cfg, int(seed), i == 0 and j == 0 and figures, detector, model, j)
        for i, name in enumerate(names)
        for j in range(n)
    ]
    label = f"{mode}" + (f"/{task}" if is_assisted(mode) else "")
    return _Run(mode, task, names, n, tasks, cfg, None if model is None else str(model), label)


def _copy_file(name: str, copy: int) -> str:
    """A trial's log file: ``<target>.npz`` for copy 0 (the plain trial), ``<target>.copy<j>.npz``."""
    return f"{name}.npz" if copy == 0 else f"{name}.copy{copy}.npz"


def _finish(
    run: _Run,
    results: list[TargetResult],
    airway: Airway,
    spec: RobotSpec,
    out_dir: str | os.PathLike[str] | None,
    seed: int,
    prov: dict[str, Any],
    figures: bool,
    gif: bool,
    phantom_info: Mapping[str, Any] | None,
    interrupted: dict[str, int] | None = None,
) -> dict[str, Any]:
    """The summary of a run from its trials' results (in the order of ``run.tasks``), and its
    files; ``prov``: the provenance recorded before the trials started (the code that ran them,
    even if the checkout changes while they run); ``interrupted``: what finished of a run stopped
    by Ctrl-C (recorded in the summary; no figures are drawn)."""
    n = run.copies
    plain = results[::n]  # copy 0 of every target: the plain trials
    records = [r.record for r in plain]
    summary: dict[str, Any] = {
        "format": "cwbc-navigation",
        "version": 1,
        "mode": run.mode,
        "task": run.task if is_assisted(run.mode) else None,
        "seed": int(seed),
        "phantom": dict(phantom_info or {"scale": airway.scale}),
        "robot": spec.name,
        "body_radius_m": float(spec.plant.rod_radius),
        "config": run.config.to_dict(),
        "controller_model": "kinematic" if run.model is None or not is_assisted(run.mode) else f"learned: {run.model}",
        "targets": records,
        "totals": summarize(records),
    }
    if n > 1:
        copies = [{**r.record, "copy": j % n} for j, r in enumerate(results)]
        per_target = ensemble_targets(copies)
        summary["ensemble"] = {
            "copies": n,
            "perturbation": {
                "norm_m": PERTURBATION_M,
                "of": "the initial actuation q (all entries metres), copies 1..n-1; copy 0 is the plain trial",
                "logged_as": "q0_perturbation in <target>.copy<j>.npz",
            },
            "targets": per_target,
            "totals": ensemble_totals(copies),
        }
        summary["copies"] = copies
    summary["provenance"] = prov
    if interrupted is not None:
        summary["interrupted"] = interrupted
        figures = False
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        airway.save(out / "phantom.json")
        for j, r in enumerate(results):
            save_npz_atomic(out / _copy_file(r.record["name"], j % n), **r.log)
        if figures:
            setup = _setup(run.mode, summary["config"], summary["controller_model"], summary["phantom"])
            named = f"{run.label} ({setup})" if setup else run.label
            _figures.plot_navigation_paths(airway, plain, out / "paths.png", title=f"{named}: tip paths")
            if any("reregistration_offset" in r.log for r in plain):
                _figures.plot_reregistration(plain, out / "reregistration.png", title=f"{named}: re-registration")
            if plain and plain[0].frames:
                _figures.plot_camera_frames(
                    plain[0].frames,
                    out / "camera_frames.png",
                    title=f"{named}, {plain[0].record['name']}: camera frames",
                )
            if gif and plain:
                _figures.write_run_gif(airway, plain[0], out / f"{plain[0].record['name']}.gif")
        if n > 1:
            write_text_atomic(out / "ensemble.csv", ensemble_csv(summary["ensemble"]["targets"]))
            write_text_atomic(out / "ensemble.md", ensemble_section(run.label, summary["ensemble"]))
        write_json_atomic(out / "summary.json", summary)
        write_json_atomic(out / "provenance.json", summary["provenance"])
    return summary


def run_navigation(
    airway: Airway,
    spec: RobotSpec,
    out_dir: str | os.PathLike[str] | None,
    mode: str = "assisted",
    task: str = "balanced",
    targets: str | Sequence[str] = "all",
    seed: int = 0,
    config: NavigationConfig | None = None,
    jobs: int | Backend = 1,
    progress: ProgressCallback | None = None,
    figures: bool = True,
    gif: bool = True,
    detector: LumenDetector | None = None,
    phantom_info: Mapping[str, Any] | None = None,
    model: str | os.PathLike[str] | None = None,
    ensemble: int = 1,
) -> dict[str, Any]:
    """Run one trial per target through :func:`cwbc.experiment.run_map` (``jobs`` worker
    processes, or a :class:`cwbc.experiment.Backend`) and write ``DIR/summary.json``,
    ``DIR/provenance.json``, ``DIR/phantom.json``, ``DIR/<name>.npz`` and the figures.  Returns the
    summary.  Results do not depend on ``jobs``.  progress : ``progress(done, total, label, info)``
    after each trial (info: reached or not, contacts, time).  ``out_dir=None`` writes nothing.  model : a
    trained residual model folder for the assisted controller (see :func:`navigate_target`;
    loaded once per worker).

    ensemble : copies per target (see :mod:`~cwbc.broncho.navigation.ensemble`) [1: the plain
    trials].  With ``n > 1`` every copy of every target is one task of the same map; the summary's
    ``targets`` and ``totals`` stay those of copy 0 (the plain trials, the same as without an
    ensemble), ``ensemble`` holds the per-target spread and the totals over all copies and
    ``copies`` every trial's record; the logs of copies ``j > 0`` are ``DIR/<name>.copy<j>.npz``,
    and ``DIR/ensemble.csv`` / ``DIR/ensemble.md`` hold the per-target table."""
    backend = experiment.get_backend(jobs)
    run = _plan(airway, spec, mode, task, targets, seed, config, figures, detector, model, ensemble)
    prov = experiment.provenance(backend=backend)
    try:  # the longest routes first, so that no long trial starts last
        results: list[TargetResult] = experiment.run_map(
            _one,
            run.tasks,
            backend,
            progress,
            label=f"navigate {run.label}",
            describe=_describe,
            cost=_costs(airway, run),
        )
    except experiment.PartialResults as exc:  # Ctrl-C: write the targets whose copies all finished, then stop
        part = _complete_targets(run, exc)
        if out_dir is None or part is None:
            raise
        sub, done = part
        info = {"targets_finished": len(sub.names), "targets_requested": len(run.names)}
        _finish(sub, done, airway, spec, out_dir, seed, prov, False, False, phantom_info, interrupted=info)
        raise
    return _finish(run, results, airway, spec, out_dir, seed, prov, figures, gif, phantom_info)


def _costs(airway: Airway, run: _Run) -> list[float]:
    """Each task's route length (m): the runner starts the longest trials first."""
    length = {n: float(np.sum(np.linalg.norm(np.diff(airway.route_centerline(n), axis=0), axis=1))) for n in run.names}
    return [length[t[2]] for t in run.tasks]


def _complete_targets(run: _Run, exc: experiment.PartialResults) -> tuple[_Run, list[TargetResult]] | None:
    """The part of an interrupted run whose targets have every copy finished (None: no target)."""
    n = run.copies
    keep = [i for i in range(len(run.names)) if all(i * n + j in exc.results for j in range(n))]
    if not keep:
        return None
    sub = dataclasses.replace(
        run,
        names=[run.names[i] for i in keep],
        tasks=[run.tasks[i * n + j] for i in keep for j in range(n)],
    )
    return sub, [exc.results[i * n + j] for i in keep for j in range(n)]


# ------------------------------------------------------------------------------ the study


def study_from_dirs(out_dir: str | os.PathLike[str], runs: Sequence[tuple[str, str]] = ALL_RUNS) -> dict[str, Any]:
    """Rebuild ``DIR/study.md``, ``study.json`` and ``modes.png`` from the ``summary.json`` of each
    run folder already in ``DIR`` (for example after re-running one mode with
    ``cwbc broncho navigate --out DIR/<run>``).  Runs without a summary are skipped; a summary
    whose mode or task does not match its folder is an error."""
    out = Path(out_dir)
    rows = []
    for mode, task in runs:
        label = run_folder(mode, task)
        f = out / label / "summary.json"
        if not f.exists():
            continue
        try:
            s = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from None
        if (
            s.get("format") != "cwbc-navigation"
            or s.get("mode") != mode
            or (is_assisted(mode) and s.get("task") != task)
        ):
            raise ValueError(
                f"{f}: expected a cwbc-navigation summary of {mode}{'/' + task if is_assisted(mode) else ''}"
            )
        rows.append({**_row(mode, task, s), "seed": s.get("seed"), "phantom": s.get("phantom")})
    if not rows:
        raise ValueError(f"no run summaries under {out} (expected {', '.join(run_folder(m, t) for m, t in runs)})")
    return _write_study(out, rows)


def _write_study(
    out: Path, rows: list[dict[str, Any]], seed: int | None = None, phantom_info: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    table = study_table(rows)
    study = {
        "format": "cwbc-navigation-study",
        "version": 1,
        "seed": seed if seed is not None else rows[0].get("seed"),
        "phantom": dict(phantom_info or rows[0].get("phantom") or {}),
        "runs": rows,
        "paper": dict(PAPER),
        "table": table,
    }
    out.mkdir(parents=True, exist_ok=True)
    # the bars of an ensemble run count its trials over all copies
    bars = [{**r, "totals": ensemble_bars(r["ensemble"]["totals"])} if r.get("ensemble") else r for r in rows]
    _figures.plot_mode_table(bars, out / "modes.png")
    ens = [r for r in rows if r.get("ensemble")]
    if ens:
        csvs = [ensemble_csv(r["ensemble"]["targets"], {"run": r["label"]}) for r in ens]
        write_text_atomic(out / "ensemble.csv", csvs[0] + "".join(c.split("\n", 1)[1] for c in csvs[1:]))
    write_text_atomic(out / "study.md", table)
    write_json_atomic(out / "study.json", study)
    return study


def _row(mode: str, task: str, s: Mapping[str, Any]) -> dict[str, Any]:
    """A study's row of one run, from its summary."""
    row = {
        "label": run_folder(mode, task),
        "mode": mode,
        "task": task if is_assisted(mode) else None,
        "totals": s["totals"],
        "targets": _brief(s["targets"]),
        "setup": _setup(mode, s.get("config"), s.get("controller_model"), s.get("phantom")),
    }
    if s.get("ensemble"):
        row["ensemble"] = s["ensemble"]
    return row


def run_study(
    airway: Airway,
    spec: RobotSpec,
    out_dir: str | os.PathLike[str],
    targets: str | Sequence[str] = "all",
    seed: int = 0,
    config: NavigationConfig | None = None,
    jobs: int | Backend = 1,
    progress: ProgressCallback | None = None,
    runs: Sequence[tuple[str, str]] = STUDY_RUNS,
    phantom_info: Mapping[str, Any] | None = None,
    model: str | os.PathLike[str] | None = None,
    ensemble: int = 1,
) -> dict[str, Any]:
    """The paper's bronchoscopy table: every (mode, task) of ``runs`` on the same targets and seed,
    each into ``DIR/<mode>[-<task>]/`` (see :func:`run_navigation`), plus ``DIR/study.json``,
    ``DIR/study.md`` (the table beside the paper's) and ``DIR/modes.png``.  model : the assisted
    controller's learned model (folder), see :func:`run_navigation`.  ensemble : copies per target
    (see :func:`run_navigation`); the table then gives rates and spreads over the copies, and
    ``DIR/ensemble.csv`` the per-target spread of every run.  Every trial of every run (all copies
    of all targets) is one task of a single :func:`cwbc.experiment.run_map`, so ``jobs`` (or a
    cluster backend) runs them all side by side; progress is counted in trials under the label
    ``study``."""
    backend = experiment.get_backend(jobs)
    out = Path(out_dir)
    plans = [_plan(airway, spec, m, t, targets, seed, config, True, None, model, ensemble) for m, t in runs]
    tasks = [task for p in plans for task in p.tasks]
    prov = experiment.provenance(backend=backend)
    cost = [c for p in plans for c in _costs(airway, p)]  # the longest routes first
    results: list[TargetResult] = experiment.run_map(
        _one, tasks, backend, progress, label="study", describe=_describe, cost=cost
    )
    rows, start = [], 0
    for p in plans:
        part, start = results[start : start + len(p.tasks)], start + len(p.tasks)
        s = _finish(p, part, airway, spec, out / run_folder(p.mode, p.task), seed, prov, True, True, phantom_info)
        rows.append(_row(p.mode, p.task, s))
    return _write_study(out, rows, seed=int(seed), phantom_info=phantom_info)
