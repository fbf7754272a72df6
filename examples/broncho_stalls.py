"""Where and why the trials of a navigation run stalled: one row per target not reached.

Backs the classification of the stalls on the unseen airways in
docs/results/bronchoscopy-what-was-tried.md.  For every logged trial ``DIR/<target>.npz`` of
``cwbc broncho navigate`` that did not reach its target (the phantom is ``DIR/phantom.json``) it
finds the stall -- the time from which the tip, projected on the route's centreline, gets less
than 3 mm farther -- and prints, over the stall:

* where the tip got to: the branch of the route and how far into it, and the share of the route;
* what held the insertion back, in steps where it made less than a quarter of the request: the
  safety filter (``speed_filtered``), the trail's lead (``lead_room``: the tip did not lead), or
  the wall; and which segment of the body was closest to the wall then;
* the share of steps in which every MPPI sample was barred (``mppi_cost >= w_obs``): the step
  only minimized the barrier's violation, whatever the references asked;
* how far the tip pointed from the goal direction (median, degrees; over 60 degrees most of the
  time: a curled tip), and the share of steps with the body shortened by more than 15 mm;
* the branch that holds the final tip deepest (``off route`` when it is not on the route).

Logs written before these keys existed (``speed_filtered``, ``lead_room``, ``mppi_cost``) get
``?`` in those columns.

    .venv/bin/python examples/broncho_stalls.py DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cwbc.broncho.airway import load_phantom
from cwbc.broncho.navigation.perception import _branch_at
from cwbc.control import CostWeights

HEADER = (
    "| phantom | target | where the tip got to (share of the route) | mm left | stall from (s) | held by filter / lead / wall "
    "(steps) | every MPPI sample barred (stall / before) | closest segment while held (p/m/d) | "
    "tip from goal (deg) | body shortened | final branch |"
)


def _project(C: np.ndarray, S: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Arc length along the polyline ``C`` (arc lengths ``S``) of the point nearest each of ``P (n, 3)``."""
    a, ab = C[:-1], np.diff(C, axis=0)
    L2 = np.maximum((ab * ab).sum(1), 1e-18)
    out = np.empty(len(P))
    for k, p in enumerate(P):
        w = np.clip(((p - a) * ab).sum(1) / L2, 0.0, 1.0)
        i = int(np.argmin(np.linalg.norm(a + w[:, None] * ab - p, axis=1)))
        out[k] = S[i] + w[i] * np.sqrt(L2[i])
    return out


def stall(run: Path, name: str, airway) -> dict:
    """The stall of the logged trial ``run/<name>.npz`` (see the module docstring)."""
    L = np.load(run / f"{name}.npz")
    t, tip, X, q, goal = L["t"], L["tip"], L["backbone"], L["q"], L["goal"]
    route = airway.path_to(airway.target(name).branch)
    C = airway.route_centerline(name)
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    starts = np.cumsum([0.0] + [airway.branch(b).length for b in route[:-1]])
    smax = np.maximum.accumulate(_project(C, S, tip))
    i0 = int(np.argmax(smax >= smax[-1] - 0.003))  # from here on less than 3 mm more progress
    b = int(np.searchsorted(starts, smax[-1], side="right") - 1)
    req, made = L["speed_request"][i0:], L["speed"][i0:]
    held = (req > 0) & (made < 0.25 * req)
    clear = airway.signed_distance(X[i0:]) - float(L["body_radius"])
    seg = np.bincount(clear.argmin(axis=1)[held] * 3 // X.shape[1], minlength=3)
    tangent = X[i0:, -1] - X[i0:, -2]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    off_goal = np.degrees(np.arccos(np.clip((tangent * goal[i0:]).sum(axis=1), -1.0, 1.0)))
    by = "? / ? / ?"
    if "speed_filtered" in L.files:
        f = held & (L["speed_filtered"][i0:] < 0.25 * req)
        lead = held & ~f & (L["lead_room"][i0:] < 0.25 * req * float(np.diff(t[:2])[0]))
        by = f"{f.sum()} / {lead.sum()} / {(held & ~f & ~lead).sum()}"
    barred = "?"
    if "mppi_cost" in L.files:
        w_obs = CostWeights().w_obs
        c = L["mppi_cost"]
        ok = np.isfinite(c)
        barred = f"{np.mean(c[i0:][ok[i0:]] >= w_obs):.2f} / {np.mean(c[:i0][ok[:i0]] >= w_obs):.2f}"
    final = _branch_at(airway, tip[-1], airway.names)
    return {
        "target": name,
        "where": f"{route[b]} +{1e3 * (smax[-1] - starts[b]):.0f} mm ({100 * smax[-1] / S[-1]:.0f} %)",
        "left_mm": 1e3 * (S[-1] - smax[-1]),
        "t_stall": float(t[i0]),
        "held_by": by,
        "barred": barred,
        "closest": "/".join(str(int(v)) for v in seg),
        "tip_from_goal_deg": float(np.median(off_goal)),
        "shortened": float(np.mean(q[i0:, 0::3].sum(axis=1) < -0.015)),
        "final_branch": final + ("" if final in route else " (off route)"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description="Where and why the trials of navigation runs stalled.")
    ap.add_argument("runs", nargs="+", type=Path, help="folders of `cwbc broncho navigate --out DIR`")
    args = ap.parse_args()
    print(HEADER)
    print("|---" * HEADER.count(" | ") + "|---|")
    for run in args.runs:
        summary = json.loads((run / "summary.json").read_text())
        airway = load_phantom(run / "phantom.json")
        seed = summary.get("phantom", {}).get("seed")
        for rec in summary["targets"]:
            if rec["reached"] or not (run / f"{rec['name']}.npz").exists():
                continue
            s = stall(run, rec["name"], airway)
            print(
                f"| {'nominal' if seed is None else seed} | {s['target']} | {s['where']} | {s['left_mm']:.0f} | {s['t_stall']:.0f} | "
                f"{s['held_by']} | {s['barred']} | {s['closest']} | {s['tip_from_goal_deg']:.0f} | "
                f"{s['shortened']:.2f} | {s['final_branch']} |"
            )


if __name__ == "__main__":
    main()
