"""Running a sweep: every missing trial of every cell in one pool of tasks through
:func:`cwbc.experiment.run_map`, each stored as it finishes, then the tables.

Files under the output folder ``DIR`` (all written atomically, :mod:`cwbc.io`):

* ``DIR/trials/<key>.json`` -- one per finished trial: its key, cell set-up, trial id, metrics.
  The key hashes the resolved set-up and the trial id (:func:`cwbc.sweep.spec.trial_key`), so a
  second call with the same spec (or a grown one) runs only the trials whose file is missing.
  Trials are stored by the driver as the backend hands them back, so an interrupted sweep keeps
  every finished trial and workers need no shared filesystem.
* ``DIR/sweep.json`` -- the plan: every cell with its coordinates, settings, resolved set-up and
  trial keys (what :func:`cwbc.sweep.paired.compare_dirs` pairs on).
* ``DIR/spec.toml`` -- the spec as given; ``DIR/provenance.json`` -- what made the result.
* the tables of :mod:`cwbc.sweep.tables` and, under ``[compare]``, the paired comparison of
  :mod:`cwbc.sweep.paired`.

Trials are those of ``cwbc simulate`` (:func:`cwbc.sim.runner.build_and_run`, with the seeds of
:func:`cwbc.sim.runner.trial_seeds`) and ``cwbc broncho navigate``
(:func:`cwbc.broncho.navigation.navigate_target`): a cell's trial ``i`` of seed ``s`` is trial
``i`` of ``cwbc simulate --seed s``, and a broncho cell's target is that target of
``cwbc broncho navigate --seed s``.
"""

from __future__ import annotations

import datetime as _dt
import functools
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from .. import experiment
from ..broncho.airway import Airway, make_airway
from ..broncho.navigation import navigate_target
from ..experiment import Backend, ProgressCallback
from ..io import to_jsonable, write_json_atomic, write_text_atomic
from ..robot import RobotSpec
from ..sim.runner import build_and_run, trial_seeds
from ..sim.scenarios import get_scenario
from .paired import paired_comparison, sides_from_arms, write_paired
from .spec import Cell, SweepSpec
from .store import FORMAT, load_trials, read_plan, trial_path
from .tables import build_tables, write_tables

__all__ = ["run_sweep", "plan_status", "tables_from_dir"]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ one trial
@functools.lru_cache(maxsize=8)
def _airway(phantom_seed: int | None) -> Airway:
    """The phantom of a broncho cell, built once per worker process."""
    return make_airway(phantom_seed)


def _simulate_trial(spec: RobotSpec, cell: Mapping[str, Any], index: int) -> dict[str, Any]:
    setup, payload = cell["setup"], cell["payload"]
    scen_ss, ctrl_seed = trial_seeds(int(setup["seed"]), index + 1)[index]
    res, _ = build_and_run(
        spec,
        get_scenario(setup["scenario"]),
        payload["factory"],
        payload["plant"],
        payload["sim"],
        index,
        scen_ss,
        ctrl_seed,
    )
    return {"metrics": res.metrics, "params": res.params}


def _broncho_trial(spec: RobotSpec, cell: Mapping[str, Any], target: str) -> dict[str, Any]:
    setup, payload = cell["setup"], cell["payload"]
    ps = setup["phantom_seed"]
    res = navigate_target(
        _airway(None if ps == "nominal" else int(ps)),
        spec,
        target,
        setup["mode"],
        setup["task"],
        payload["config"],
        int(setup["seed"]),
    )
    rec = dict(res.record)
    return {"metrics": {k: v for k, v in rec.items() if k not in ("name", "route")}, "params": {"route": rec["route"]}}


def _trial(kind: str, spec: RobotSpec, cell: Mapping[str, Any], trial: Any, key: str) -> dict[str, Any]:
    """One trial of a cell -> its stored record (JSON-ready); runs in a worker."""
    t0 = time.perf_counter()
    out = _simulate_trial(spec, cell, int(trial)) if kind == "simulate" else _broncho_trial(spec, cell, str(trial))
    return to_jsonable(
        {
            "format": FORMAT + "-trial",
            "key": key,
            "trial": trial,
            "setup_key": cell["setup_key"],
            "coords": cell["coords"],
            "settings": cell["settings"],
            **out,
            "wall_s": time.perf_counter() - t0,
        }
    )


# ---------------------------------------------------------------------------- the store
class _StoringBackend:
    """A :class:`cwbc.experiment.Backend` that hands every result to ``store`` (in the driver, as
    it comes back) before run_map sees it: a sweep keeps its finished trials when it stops."""

    def __init__(self, inner: Backend, store: Callable[[int, Any], None]) -> None:
        self.inner = inner
        self.store = store

    def imap(self, fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, Any]]:
        for i, res in self.inner.imap(fn, tasks):
            self.store(i, res)
            yield i, res

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()


def _describe(rec: Mapping[str, Any]) -> str:
    m = rec["metrics"]
    if "reached" in m:
        return f"{rec['trial']}: {'reached' if m['reached'] else 'NOT reached'}, {m['wall_contacts']} contacts"
    rmse = m.get("tip_rmse_m")
    return f"trial {rec['trial']}: tip RMSE {rmse * 1e3:.2f} mm" if rmse is not None else f"trial {rec['trial']}"


# ------------------------------------------------------------------------------- the plan
def _cell_record(cell: Cell) -> dict[str, Any]:
    return to_jsonable(
        {
            "index": cell.index,
            "coords": cell.coords,
            "arm": cell.arm,
            "settings": cell.settings,
            "setup_key": cell.key,
            "setup": cell.setup,
            "trials": cell.trials,
            "trial_keys": cell.trial_keys(),
        }
    )


def _plan(spec: SweepSpec) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": 1,
        "kind": spec.kind,
        "spec": spec.source,
        "description": spec.description,
        "axes": to_jsonable({**spec.axes, **spec.settings_axes}),
        "fixed": to_jsonable(spec.fixed),
        "compare": to_jsonable(spec.arms),
        "tolerances": spec.tolerances,
        "cells": [_cell_record(c) for c in spec.cells],
    }


def plan_status(spec: SweepSpec, out: str | os.PathLike[str]) -> dict[str, Any]:
    """How many of the spec's trials are stored under ``out`` and how many would run."""
    keys = sorted({k for c in spec.cells for k in c.trial_keys()})
    stored = load_trials(out, keys)
    return {"cells": len(spec.cells), "trials": len(keys), "stored": len(stored), "to_run": len(keys) - len(stored)}


# -------------------------------------------------------------------------------- running
def _arm_labels(arms: Mapping[str, Mapping[str, Any]] | None) -> dict[str, str]:
    """``{"a": "mppi.lq_guide=0.75", "b": ...}``: what each compare arm sets."""
    return {a: ", ".join(f"{k}={v!r}" for k, v in s.items()) or "defaults" for a, s in (arms or {}).items()}


def _write_results(out: Path, plan: Mapping[str, Any], stored: Mapping[str, Mapping[str, Any]]) -> tuple[Any, Any]:
    """The tables and, for a plan with two compare arms, the paired comparison, from the stored trials."""
    tables = build_tables(plan, stored)
    write_tables(out, tables)
    paired = None
    if plan.get("compare") is not None:
        side_a, side_b = sides_from_arms(plan, stored)
        tol = plan.get("tolerances", {})
        paired = paired_comparison(side_a, side_b, plan["kind"], tol, ("a", "b"), _arm_labels(plan["compare"]))
        write_paired(out, paired)
    return tables, paired


def tables_from_dir(out: str | os.PathLike[str]) -> dict[str, Any]:
    """Rewrite the tables (and the paired comparison) of a sweep folder from the trials stored in
    it, running nothing: the state of a sweep still running or stopped part way (a cell's ``n``
    counts its stored trials).  Returns ``{"stored": n, "trials": n, "tables": ..., "paired": ...}``."""
    out = Path(out)
    plan = read_plan(out)
    keys = sorted({k for c in plan["cells"] for k in c["trial_keys"]})
    stored = load_trials(out, keys)
    tables, paired = _write_results(out, plan, stored)
    return {"stored": len(stored), "trials": len(keys), "tables": tables, "paired": paired}


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike[str],
    jobs: int | Backend = 1,
    progress: ProgressCallback | None = None,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every trial of ``spec`` not yet stored under ``out`` in one pool of tasks, then write the
    tables (and the paired comparison under ``[compare]``).

    jobs : worker processes (-1: every core) or a :class:`cwbc.experiment.Backend` (e.g. a cluster);
    progress : ``progress(done, total, "sweep", info)`` after each finished trial.  Returns
    ``{"ran": n, "reused": n, "tables": ..., "paired": ... or None, "out": DIR}``.  Results do not
    depend on ``jobs``; trials with identical set-ups (e.g. two compare arms that agree) run once.
    """
    out = Path(out)
    backend = experiment.get_backend(jobs)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "spec.toml", spec.text)
    write_json_atomic(out / "sweep.json", _plan(spec))

    todo: dict[str, tuple[Cell, Any]] = {}
    for cell in spec.cells:
        for t, k in zip(cell.trials, cell.trial_keys(), strict=True):
            todo.setdefault(k, (cell, t))
    stored = load_trials(out, list(todo))
    missing = [(k, c, t) for k, (c, t) in todo.items() if k not in stored]
    log.info("sweep: %d trial(s), %d stored, %d to run", len(todo), len(stored), len(missing))

    def task(key: str, cell: Cell, trial: Any) -> tuple[Any, ...]:
        light = {
            "setup": cell.setup,
            "setup_key": cell.key,
            "payload": cell.payload,
            "coords": cell.coords,
            "settings": cell.settings,
        }
        return (spec.kind, spec.robot, light, trial, key)

    tasks = [task(k, c, t) for k, c, t in missing]
    commit = experiment.provenance(backend=backend).get("git_commit")

    def store(i: int, rec: dict[str, Any]) -> None:
        rec = {
            **rec,
            "git_commit": commit,
            "stored_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        write_json_atomic(trial_path(out, missing[i][0]), rec)
        stored[missing[i][0]] = rec

    t0 = time.perf_counter()
    if tasks:
        experiment.run_map(_trial, tasks, _StoringBackend(backend, store), progress, label="sweep", describe=_describe)
    wall = time.perf_counter() - t0
    stale = sorted({str(r.get("git_commit")) for r in stored.values()} - {str(commit), "None"})
    if stale:
        log.warning("sweep: some stored trials were made by another commit (%s); use a new folder to rerun them", stale)

    tables, paired = _write_results(out, read_plan(out), stored)
    prov = experiment.provenance(
        command=command,
        backend=backend,
        sweep={
            "spec": spec.source,
            "cells": len(spec.cells),
            "trials": len(todo),
            "ran": len(tasks),
            "reused": len(todo) - len(tasks),
            "wall_s_of_this_call": wall,
            "trial_commits": sorted({str(r.get("git_commit")) for r in stored.values()}),
        },
    )
    experiment.write_provenance(out, prov)
    return {"out": out, "ran": len(tasks), "reused": len(todo) - len(tasks), "tables": tables, "paired": paired}
