"""Wall time of the bronchoscopy step: seconds of wall (and CPU) time per simulated second of
assisted trials, beside the pre-change wall grid in the same run, and a bit-for-bit check of the
trial logs against a run saved at another commit.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_broncho.py \\
        [--targets RB1,LB6,RB6,LB1+2] [--tasks balanced,clearance] [--time-limit 40] \\
        [--repeats 1] [--save DIR] [--compare DIR] [--no-eager] [--profile N] [--breakdown]

Trials: ``navigate_target`` on the nominal phantom, seed 0, the default robot and settings but
``--time-limit`` simulated seconds (a trial ends there or at its target), one core.  Rows:

* ``now`` -- the library as it is (the route's wall grid filled lazily, :meth:`Airway.sdf_grid`);
* ``eager grid`` -- the same trial with the wall grid computed whole before the trial and the
  grid cache emptied first (``sdf_grid(lazy=False)``: what every trial paid before the lazy
  grid), and whether its log equals the ``now`` log bit for bit.  Skipped with ``--no-eager``
  or where ``sdf_grid`` has no ``lazy`` (older commits).

The other changes of the same work (coordinate-major grid lookups and point placement, one
frame per distinct advance in ``InsertionStage.predict``, the shading of the endoscope image
only when read, ...) have no switch; their before numbers come from this script run at the
commit before them, ``--save DIR`` there and ``--compare DIR`` here (every log array of every
trial must be equal; the records are printed beside each other).  Medians over trials of
(wall or CPU) s per simulated s; CPU is the process time, a steadier measure on a shared machine.

``--breakdown`` runs the first trial once more with the main pieces of a step wrapped in CPU-time
counters and prints each one's ms per simulated second (nested pieces are indented; a piece's
time includes those below it).  ``--profile N`` runs the first trial once more under cProfile and prints its N functions with the
most cumulative and the most own time (the profiler's overhead inflates the Python-heavy ones).

Goal (issue 25, item 3): 3x less wall time per simulated second of an assisted trial.
"""

from __future__ import annotations

import argparse
import cProfile
import inspect
import json
import os
import pstats
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from cwbc.broncho.airway import Airway, make_airway  # noqa: E402
from cwbc.broncho.navigation import NavigationConfig  # noqa: E402
from cwbc.broncho.navigation.study import navigate_target  # noqa: E402
from cwbc.robot import RobotSpec  # noqa: E402

RECORD = ("reached", "time_s", "wall_contacts", "min_clearance_m", "path_length_m")


def run(airway: Airway, spec: RobotSpec, target: str, task: str, time_limit: float, eager: bool) -> dict:
    """One trial: its record, log and timings (``eager``: the wall grid computed whole first)."""
    cfg = NavigationConfig(time_limit=time_limit)
    original = Airway.sdf_grid
    if eager:
        from cwbc.broncho.airway import tree

        tree._GRID_CACHE.clear()

        def whole(self, branches=None, spacing=0.0015, margin=0.01, lazy=True):  # type: ignore[no-untyped-def]
            return original(self, branches, spacing, margin, lazy=False)

        Airway.sdf_grid = whole  # type: ignore[method-assign]
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        r = navigate_target(airway, spec, target, "assisted", task, cfg, seed=0)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        Airway.sdf_grid = original  # type: ignore[method-assign]
        if eager:
            tree._GRID_CACHE.clear()
    sim = float(r.record["time_s"])
    return {"record": r.record, "log": r.log, "wall": wall, "cpu": cpu, "sim": sim}


def breakdown(airway: Airway, spec: RobotSpec, target: str, task: str, time_limit: float) -> None:
    """One trial with the main pieces of a step wrapped in CPU-time counters (thread time)."""
    import cwbc.broncho.navigation.episode as ep
    import cwbc.broncho.navigation.perception as per
    import cwbc.control.linearized_cost as lc
    from cwbc.broncho.insertion import ContactMonitor, InsertionStage
    from cwbc.broncho.lumen import ClassicalLumenDetector
    from cwbc.broncho.navigation.assisted import MovingWall
    from cwbc.control import MPPI, ManagedController
    from cwbc.geometry import GridSDF

    pieces = [  # (owner, attribute, label); the order of the printout
        (Airway, "sdf_grid", "route wall grid (build)"),
        (per.Perception, "observe", "perception"),
        (per, "render_depth", "  camera render"),
        (ClassicalLumenDetector, "detect", "  lumen detection"),
        (ep, "follow_the_leader", "references (follow the leader)"),
        (ManagedController, "step", "controller (task manager + MPPI)"),
        (MPPI, "step", "  MPPI step"),
        (lc, "linear_min_distance", "    obstacle distances"),
        (MovingWall, "_signed_distance", "      wall lookups (moving base)"),
        (ep, "_shield", "safety filter"),
        (InsertionStage, "predict", "base poses over the horizon (all callers)"),
        (GridSDF, "__call__", "grid lookups, point-major (all callers)"),
        (GridSDF, "at_columns", "grid lookups, coordinate-major (all callers)"),
        (ep, "_wall_blocks", "wall stops the body"),
        (ContactMonitor, "update", "contact monitor"),
    ]
    spent: dict[str, float] = {}
    saved = []
    for owner, name, label in pieces:
        if not hasattr(owner, name):  # a piece of another commit
            continue
        f = getattr(owner, name)
        saved.append((owner, name, f))

        def timed(*a, _f=f, _label=label, **k):  # type: ignore[no-untyped-def]
            t0 = time.thread_time()
            try:
                return _f(*a, **k)
            finally:
                spent[_label] = spent.get(_label, 0.0) + time.thread_time() - t0

        setattr(owner, name, timed)
    try:
        r = run(airway, spec, target, task, time_limit, eager=False)
    finally:
        for owner, name, f in saved:
            setattr(owner, name, f)
    print(
        f"--- {task} {target}: {r['sim']:.2f} simulated s, CPU {r['cpu']:.2f} s = {r['cpu'] / r['sim'] * 1e3:.0f} ms per simulated s"
    )
    for _, _, label in pieces:
        if label in spent:
            print(f"  {label:46s} {spent[label] / r['sim'] * 1e3:7.1f} ms per simulated s")


def same_log(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default="RB1,LB6,RB6,LB1+2")
    ap.add_argument("--tasks", default="balanced,clearance")
    ap.add_argument("--time-limit", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--save", type=Path, default=None, help="write each trial's record and log here")
    ap.add_argument("--compare", type=Path, default=None, help="compare the logs with a --save folder")
    ap.add_argument("--no-eager", action="store_true", help="skip the eager-grid rows")
    ap.add_argument("--profile", type=int, default=0, help="profile the first trial: its top N functions")
    ap.add_argument("--breakdown", action="store_true", help="the first trial's CPU time by piece")
    args = ap.parse_args()
    airway, spec = make_airway(None), RobotSpec.default()
    if args.breakdown:
        breakdown(airway, spec, args.targets.split(",")[0], args.tasks.split(",")[0], args.time_limit)
    if args.profile:
        task, target = args.tasks.split(",")[0], args.targets.split(",")[0]
        prof = cProfile.Profile()
        prof.runcall(run, airway, spec, target, task, args.time_limit, False)
        for key in ("cumulative", "tottime"):
            print(f"--- {task} {target}, {args.time_limit:g} s: top {args.profile} by {key}")
            pstats.Stats(prof).strip_dirs().sort_stats(key).print_stats(args.profile)
    eager = not args.no_eager and "lazy" in inspect.signature(Airway.sdf_grid).parameters
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[tuple[float, float]]] = {"now": [], "eager grid": []}
    same_eager, same_saved, n_saved = [], [], 0
    print(
        f"{'trial':22s} {'sim s':>6s} {'wall s':>7s} {'wall/sim':>8s} {'cpu/sim':>8s}  eager grid: wall/sim cpu/sim log"
    )
    for task in args.tasks.split(","):
        for target in args.targets.split(","):
            for rep in range(args.repeats):
                r = run(airway, spec, target, task, args.time_limit, eager=False)
                rows["now"].append((r["wall"] / r["sim"], r["cpu"] / r["sim"]))
                line = f"{task + ' ' + target:22s} {r['sim']:6.2f} {r['wall']:7.2f} {rows['now'][-1][0]:8.3f} {rows['now'][-1][1]:8.3f}"
                if eager:
                    e = run(airway, spec, target, task, args.time_limit, eager=True)
                    rows["eager grid"].append((e["wall"] / e["sim"], e["cpu"] / e["sim"]))
                    same_eager.append(same_log(r["log"], e["log"]))
                    w, c = rows["eager grid"][-1]
                    line += f"  {w:8.3f} {c:8.3f} {'identical' if same_eager[-1] else 'DIFFERENT'}"
                print(line, flush=True)
                if rep:
                    continue
                name = f"{task}-{target}"
                if args.save:
                    np.savez(args.save / f"{name}.npz", **r["log"])
                    rec = {k: r["record"][k] for k in RECORD}
                    (args.save / f"{name}.json").write_text(json.dumps(rec, indent=1))
                if args.compare and (args.compare / f"{name}.npz").exists():
                    with np.load(args.compare / f"{name}.npz") as old:
                        same_saved.append(same_log({k: old[k] for k in old.files}, r["log"]))
                    n_saved += 1
                    before = json.loads((args.compare / f"{name}.json").read_text())
                    print(
                        f"    vs {args.compare}: log {'identical' if same_saved[-1] else 'DIFFERENT'}; record", end=""
                    )
                    print(
                        "".join(f" {k} {before[k]} -> {r['record'][k]}" for k in RECORD if before[k] != r["record"][k])
                        or " the same"
                    )
    print("\nmedian over trials (s per simulated s):")
    for label, vals in rows.items():
        if vals:
            a = np.array(vals)
            print(f"  {label:12s} wall {np.median(a[:, 0]):.3f}  cpu {np.median(a[:, 1]):.3f}  ({len(a)} trials)")
    if same_eager:
        print(f"eager-grid logs identical to the lazy ones: {sum(same_eager)} of {len(same_eager)}")
    if args.compare:
        print(f"logs identical to {args.compare}: {sum(same_saved)} of {n_saved}")


if __name__ == "__main__":
    main()
