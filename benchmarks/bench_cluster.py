"""The Ray backend against the joblib one, side by side: whole commands, wall time, identity.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_cluster.py [--out DIR] [--repeats N] [--joined PORT]

Runs, one after the other, as a user would type them (each a fresh process, so every run pays
its own start-up: Python imports, joblib's worker processes, or the start of a private Ray):

* ``cwbc broncho navigate`` (assisted, 4 targets or ``--targets``, ``--time-limit``, by default the command's
  100 s) with ``--jobs 2`` and with ``--cluster local --jobs 2`` (a 2-CPU private Ray);
* ``cwbc simulate --scenario circle --trials 50`` (its default 20 s per trial) with ``--jobs 2``
  and ``--cluster local --jobs 2``, and ``--cluster local --jobs 1`` for the scaling from one
  to two workers (trials per minute, start-up included);
* with ``--joined PORT``, both commands also with ``--cluster 127.0.0.1:PORT`` against a 2-CPU
  cluster started once for the whole benchmark (``ray start --head``), the way a group's
  cluster is used: the private Ray's start-up (about 7 s here) is then not part of a command.

With ``--repeats N`` every run is made N times (the joblib / Ray order alternating from one
repeat to the next) and the table shows the median wall times.  Checks that each Ray run's results are the joblib run's (every array and metric but the
wall-clock timings) and prints a Markdown table: wall time, ratio Ray / joblib against the goals
(broncho within 10 %, simulate within 20 %), trials per minute.  Timings on a shared machine are
noisy: compare only the rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = "RB1,RB4,LB6,LB10"  # two short routes, two long ones (0.52 / 0.65 / 0.64 / 0.71 m)


def _cwbc() -> list[str]:
    exe = Path(sys.executable).with_name("cwbc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "cwbc_cli.main"]


def _run(args: list[str]) -> float:
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": os.environ.get("RAY_USAGE_STATS_ENABLED", "0")}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    t0 = time.perf_counter()
    r = subprocess.run([*_cwbc(), *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"cwbc {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return wall


#: The wall-clock timing arrays of a trial file (they differ between any two runs).
TIMINGS = ("step_time", "model_time", "solve_time")


def _ray_cli(args: list[str]) -> None:
    ray = Path(sys.executable).with_name("ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    r = subprocess.run([str(ray), *args], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"ray {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


def _same_npz(a: Path, b: Path) -> bool:
    with np.load(a) as x, np.load(b) as y:
        keys = [k for k in x.files if k not in TIMINGS]
        # NaN marks "no value" in some logs (e.g. mppi_cost in a step without an MPPI call): equal where both are NaN
        return set(x.files) == set(y.files) and all(
            np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind in "fc") for k in keys
        )


def _strip(d: object) -> object:
    """A record without its wall-clock timings (keys with 'wall_time' or 'step_time')."""
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if "wall_time" not in k and not any(t in k for t in TIMINGS)}
    if isinstance(d, list):
        return [_strip(v) for v in d]
    return d


def _identical(a: Path, b: Path, key: str) -> bool:
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    npz = sorted(p.name for p in a.glob("*.npz"))
    return (
        _strip(sa[key]) == _strip(sb[key])
        and npz == sorted(p.name for p in b.glob("*.npz"))
        and all(_same_npz(a / n, b / n) for n in npz)
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="keep the runs' folders and bench.json here (default: a temp dir)")
    ap.add_argument(
        "--time-limit", type=float, default=100.0, help="simulated seconds per broncho target (the command's default)"
    )
    ap.add_argument(
        "--targets",
        default=TARGETS,
        help=f"broncho targets, comma-separated (default {TARGETS}; more targets: a longer command, over "
        "which a private Ray's fixed start-up weighs less)",
    )
    ap.add_argument("--trials", type=int, default=50, help="simulate trials")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each command (median wall time)")
    ap.add_argument(
        "--joined",
        type=int,
        default=None,
        metavar="PORT",
        help="also time both commands joining a running 2-CPU cluster (`ray start --head --port PORT`, "
        "started and stopped here): a research group's cluster is up before the command",
    )
    a = ap.parse_args()
    n_nav = len([t for t in a.targets.split(",") if t.strip()])
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    root.mkdir(parents=True, exist_ok=True)
    nav = ["broncho", "navigate", "--mode", "assisted", "--targets", a.targets, "--time-limit", str(a.time_limit)]
    nav += ["--no-gif", "--quiet"]
    sim = ["simulate", "--scenario", "circle", "--trials", str(a.trials), "--no-figures", "--quiet"]
    runs = {
        "broncho joblib": [*nav, "--jobs", "2", "--out", str(root / "nav-joblib")],
        "broncho ray": [*nav, "--cluster", "local", "--jobs", "2", "--out", str(root / "nav-ray")],
        "simulate joblib": [*sim, "--jobs", "2", "--out", str(root / "sim-joblib")],
        "simulate ray": [*sim, "--cluster", "local", "--jobs", "2", "--out", str(root / "sim-ray")],
        "simulate ray 1 worker": [*sim, "--cluster", "local", "--jobs", "1", "--out", str(root / "sim-ray1")],
    }
    if a.joined is not None:
        addr = f"127.0.0.1:{a.joined}"
        runs["broncho ray joined"] = [*nav, "--cluster", addr, "--jobs", "2", "--out", str(root / "nav-joined")]
        runs["simulate ray joined"] = [*sim, "--cluster", addr, "--jobs", "2", "--out", str(root / "sim-joined")]
        _ray_cli(["start", "--head", "--port", str(a.joined), "--num-cpus", "2", "--include-dashboard=false"])
    walls: dict[str, list[float]] = {name: [] for name in runs}
    try:
        for rep in range(a.repeats):
            names = list(runs)
            if rep % 2:  # alternate which of each pair goes first
                names = [names[1], names[0], names[3], names[2], *names[4:]]
            for name in names:
                walls[name].append(_run(runs[name]))
                print(f"repeat {rep + 1}, {name}: {walls[name][-1]:.1f} s", file=sys.stderr)
    finally:
        if a.joined is not None:
            _ray_cli(["stop"])
    wall = {name: float(np.median(w)) for name, w in walls.items()}
    same_nav = _identical(root / "nav-joblib", root / "nav-ray", "targets")
    same_sim = _identical(root / "sim-joblib", root / "sim-ray", "trials") and _identical(
        root / "sim-joblib", root / "sim-ray1", "trials"
    )
    r_nav = wall["broncho ray"] / wall["broncho joblib"]
    r_sim = wall["simulate ray"] / wall["simulate joblib"]
    per_min = {k: 60.0 * a.trials / wall[k] for k in ("simulate joblib", "simulate ray", "simulate ray 1 worker")}
    rows = [
        "| run | wall (s) | ray / joblib | goal | identical to joblib | trials / min |",
        "|---|---|---|---|---|---|",
        f"| broncho navigate, {n_nav} targets, --jobs 2 (joblib) | {wall['broncho joblib']:.1f} | | | | "
        f"{60.0 * n_nav / wall['broncho joblib']:.1f} |",
        f"| broncho navigate, {n_nav} targets, --cluster local (2 CPUs) | {wall['broncho ray']:.1f} | {r_nav:.3f} | "
        f"<= 1.10 {'met' if r_nav <= 1.10 else 'missed'} | {same_nav} | {60.0 * n_nav / wall['broncho ray']:.1f} |",
        f"| simulate circle, {a.trials} trials, --jobs 2 (joblib) | {wall['simulate joblib']:.1f} | | | | "
        f"{per_min['simulate joblib']:.1f} |",
        f"| simulate circle, {a.trials} trials, --cluster local (2 CPUs) | {wall['simulate ray']:.1f} | {r_sim:.3f} | "
        f"<= 1.20 {'met' if r_sim <= 1.20 else 'missed'} | {same_sim} | {per_min['simulate ray']:.1f} |",
        f"| simulate circle, {a.trials} trials, --cluster local --jobs 1 (1 CPU) | {wall['simulate ray 1 worker']:.1f} "
        f"| | | {same_sim} | {per_min['simulate ray 1 worker']:.1f} |",
    ]
    if a.joined is not None:
        same_joined = _identical(root / "nav-joblib", root / "nav-joined", "targets") and _identical(
            root / "sim-joblib", root / "sim-joined", "trials"
        )
        for name, ref, goal in (
            ("broncho ray joined", "broncho joblib", 1.10),
            ("simulate ray joined", "simulate joblib", 1.20),
        ):
            r = wall[name] / wall[ref]
            rows.append(
                f"| {name.split()[0]}, joining a running 2-CPU cluster | {wall[name]:.1f} | {r:.3f} | "
                f"<= {goal:.2f} {'met' if r <= goal else 'missed'} | {same_joined} | |"
            )
    scaling = per_min["simulate ray"] / per_min["simulate ray 1 worker"]
    table = "\n".join(rows) + f"\n\nray, 1 -> 2 workers: {scaling:.2f}x the trials per minute (start-up included)\n"
    print(table)
    rec = {
        "wall_s": wall,
        "wall_s_all": walls,
        "repeats": a.repeats,
        "ratio_broncho": r_nav,
        "ratio_simulate": r_sim,
        "trials_per_min": per_min,
    }
    rec |= {"scaling_1_to_2": scaling, "identical_broncho": same_nav, "identical_simulate": same_sim}
    rec |= {"time_limit_s": a.time_limit, "targets": a.targets, "trials": a.trials, "table": table}
    (root / "bench.json").write_text(json.dumps(rec, indent=2))
    print(f"runs in {root}", file=sys.stderr)


if __name__ == "__main__":
    main()
