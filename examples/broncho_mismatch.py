"""Which part of the Cosserat plant's mismatch costs the assisted navigation, and is it prediction?

Backs two claims of docs/results/bronchoscopy-set-ups.md ("The learned model does not recover it"):

1. ``isolate``: the assisted mode (balanced, seed 0) on one target with the Cosserat plant under
   gravity alone (no tendon coupling) and under the tendon coupling alone (no gravity), beside
   both together and the kinematic plant.  Four trials, run two at a time (a few minutes).
2. ``predict LOG``: from a logged Cosserat trial (``DIR/<target>.npz`` of ``cwbc broncho navigate
   --plant cosserat``), how well one control step's tip motion is predicted from the logged
   actuation change by the kinematic model's Jacobian, and by a learned model (``--model DIR``).

    .venv/bin/python examples/broncho_mismatch.py isolate --target RB9
    .venv/bin/python examples/broncho_mismatch.py predict results/broncho-study6-cosserat/assisted-balanced/RB9.npz \
        --model results/learn-airway/model
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from joblib import Parallel, delayed

from cwbc.broncho import make_airway
from cwbc.broncho.navigation import NavigationConfig, navigate_target, with_extension_limit
from cwbc.model import backbone
from cwbc.robot import RobotSpec


def _trial(target: str, label: str, plant: str, gravity, coupling: float) -> tuple[str, dict]:
    spec = RobotSpec.default()
    spec = dataclasses.replace(spec, plant=dataclasses.replace(spec.plant, tendon_coupling=coupling))
    cfg = NavigationConfig(plant=plant, gravity=gravity)
    return label, navigate_target(make_airway(None), spec, target, "assisted", "balanced", cfg, seed=0).record


def isolate(target: str, jobs: int) -> None:
    c = RobotSpec.default().plant.tendon_coupling
    runs = [
        ("kinematic plant", "nominal", (0.0, -9.81, 0.0), c),
        ("Cosserat: gravity and coupling", "cosserat", (0.0, -9.81, 0.0), c),
        ("Cosserat: gravity alone", "cosserat", (0.0, -9.81, 0.0), 0.0),
        ("Cosserat: coupling alone", "cosserat", (0.0, 0.0, 0.0), c),
    ]
    for label, r in Parallel(n_jobs=jobs)(delayed(_trial)(target, *a) for a in runs):
        print(
            f"{target}, {label}: {'reached' if r['reached'] else 'NOT reached'} at {r['time_s']:.1f} s, "
            f"{r['wall_contacts']} contacts, smallest clearance {1e3 * r['min_clearance_m']:.2f} mm"
        )


def predict(log: str, model_dir: str | None, every: int = 20) -> None:
    spec = with_extension_limit(RobotSpec.default(), 0.01)
    z = np.load(log)
    q, base, X = z["q"], z["base"], z["backbone"]
    models = {"kinematic Jacobian": lambda qq: backbone(spec, qq, 10)}
    if model_dir:
        from cwbc.learn import HybridModel

        hm = HybridModel.load(model_dir)
        models["learned model"] = lambda qq: hm.backbone(qq, 10)
    ks = np.arange(0, len(q) - 1, every)
    moved, err = [], {k: [] for k in models}
    for k in ks:
        R0, p0, R1, p1 = base[k, :3, :3], base[k, :3, 3], base[k + 1, :3, :3], base[k + 1, :3, 3]
        tip0, tip1 = R0.T @ (X[k, -1] - p0), R1.T @ (X[k + 1, -1] - p1)  # the rod's tip, base frames
        moved.append(np.linalg.norm(tip1 - tip0))
        for name, f in models.items():
            d = f(np.stack([q[k], q[k + 1]]))[:, -1]
            err[name].append(np.linalg.norm(tip0 + d[1] - d[0] - tip1))
    print(f"{log}: {len(ks)} steps, tip moved {1e3 * np.median(moved):.3f} mm per step (median)")
    for name, e in err.items():
        print(
            f"  {name}: one-step tip prediction error {1e3 * np.median(e):.4f} mm median "
            f"({100 * np.median(e) / np.median(moved):.0f} % of the motion)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("isolate")
    a.add_argument("--target", default="RB9")
    a.add_argument("--jobs", type=int, default=2)
    b = sub.add_parser("predict")
    b.add_argument("log")
    b.add_argument("--model", default=None)
    args = ap.parse_args()
    if args.cmd == "isolate":
        isolate(args.target, args.jobs)
    else:
        predict(args.log, args.model)


if __name__ == "__main__":
    main()
