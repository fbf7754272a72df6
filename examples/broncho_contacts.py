"""Where the wall contacts of a navigation run happen: which part of the body, and in which branch.

Backs the reading of the joystick baseline in docs/results/bronchoscopy.md ("its first contact is
at the carina or in a main bronchus ... 57 % at the tip"): for every contact (a rising edge of
``in_contact`` in a logged trial ``DIR/<target>.npz`` of ``cwbc broncho navigate``) it finds the
backbone point nearest the wall (the wall is the phantom's, ``DIR/phantom.json``) and the branch of
the route the tip is in, and prints the counts and each trial's first contact.

With ``--near MM,...`` it also prints, for each run, the share of the time the body is within
each distance of the wall, over the targets that every run given reached (the check, in
docs/results/bronchoscopy.md, of what the clearance task keeps beyond its safety filter's margin).

    .venv/bin/python examples/broncho_contacts.py results/broncho-study6/joystick
    .venv/bin/python examples/broncho_contacts.py results/broncho-study6/assisted-{balanced,clearance,advance} --near 1,1.5,2,3
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from cwbc.broncho.airway import TARGET_NAMES, load_phantom
from cwbc.broncho.navigation.perception import _branch_at


def contacts(run: Path, n_segments: int = 3) -> dict:
    """Counts over the logged trials in ``run``: ``part`` (tip or segment of the nearest point),
    ``branch`` (where the tip is), ``first`` [(target, branch, t)] and ``trials`` read."""
    airway = load_phantom(run / "phantom.json")
    part: collections.Counter = collections.Counter()
    branch: collections.Counter = collections.Counter()
    first, trials = [], 0
    for name in TARGET_NAMES:
        f = run / f"{name}.npz"
        if not f.exists():
            continue
        trials += 1
        d = np.load(f)
        route = airway.path_to(airway.target(name).branch)
        X, on, r = d["backbone"], d["in_contact"].astype(bool), float(d["body_radius"])
        m = X.shape[1]
        edges = np.nonzero(on & ~np.concatenate([[False], on[:-1]]))[0]
        for k in edges:
            j = int(np.argmin(airway.signed_distance(X[k]) - r))
            part["tip" if j == m - 1 else f"segment {min(j * n_segments // m, n_segments - 1) + 1}"] += 1
            branch[_branch_at(airway, X[k, -1], route)] += 1
        if len(edges):
            k = int(edges[0])
            first.append((name, _branch_at(airway, X[k, -1], route), float(d["t"][k])))
    if not trials:
        raise SystemExit(f"no trial logs (<target>.npz) under {run}")
    return {"part": part, "branch": branch, "first": first, "trials": trials}


def near_wall(runs: list[Path], distances_mm: list[float]) -> tuple[list[str], dict]:
    """The targets every run reached, and per run the share of their logged steps with the body
    closer to the wall than each distance (``clearance`` of the logs)."""
    reached = []
    for run in runs:
        summary = json.loads((run / "summary.json").read_text())
        reached.append({t["name"] for t in summary["targets"] if t["reached"]})
    common = [n for n in TARGET_NAMES if all(n in r for r in reached)]
    share = {}
    for run in runs:
        c = np.concatenate([np.load(run / f"{n}.npz")["clearance"] for n in common]) if common else np.zeros(0)
        share[run] = [float(np.mean(c < d * 1e-3)) if c.size else float("nan") for d in distances_mm]
    return common, share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (summary.json, phantom.json, <target>.npz)")
    ap.add_argument("--near", default=None, help="distances in mm, e.g. 1,1.5,2,3: time within them of the wall")
    a = ap.parse_args()
    try:
        dist = [float(x) for x in a.near.split(",")] if a.near else []
    except ValueError:
        ap.error(f"--near must be comma-separated distances in mm, e.g. 1,1.5,2, got {a.near!r}")
    if any(not d > 0 for d in dist):
        ap.error(f"--near distances must be > 0 mm, got {a.near!r}")
    try:
        _report(a.runs, dist)
    except (ValueError, OSError, KeyError) as exc:
        ap.error(str(exc))


def _report(runs: list[Path], dist: list[float]) -> None:
    total: collections.Counter = collections.Counter()
    for run in runs:
        c = contacts(run)
        n = sum(c["part"].values())
        total.update(c["part"])
        print(f"{run}: {n} contacts in {c['trials']} trials")
        print(
            "  nearest point: "
            + ", ".join(f"{k} {v} ({100 * v / max(n, 1):.0f} %)" for k, v in sorted(c["part"].items()))
        )
        print("  tip in: " + ", ".join(f"{k} {v}" for k, v in c["branch"].most_common()))
        print("  first contact: " + ", ".join(f"{t} {b} {s:.1f} s" for t, b, s in c["first"]))
    if len(runs) > 1:
        n = sum(total.values())
        print("all: " + ", ".join(f"{k} {v} ({100 * v / max(n, 1):.0f} %)" for k, v in sorted(total.items())))
    if dist:
        common, share = near_wall(runs, dist)
        print(f"time within a distance of the wall, over the {len(common)} targets every run reached:")
        for run, v in share.items():
            print(f"  {run}: " + ", ".join(f"{d:g} mm {100 * x:.1f} %" for d, x in zip(dist, v)))


if __name__ == "__main__":
    main()
