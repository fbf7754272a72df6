"""Does a stronger or faster joystick operator reach more targets?  A check of docs/results/bronchoscopy.md.

Runs the joystick mode (nominal phantom, seed 0) on a few targets with the default operator
(:class:`cwbc.broncho.navigation.JoystickParams`) and five variants: a steering gain of 2.0
instead of 0.8 rad/s per rad, a camera frame every 0.1 s instead of 0.4 s, both, insertion
at 8 instead of 15 mm/s, and the earlier body (every segment bent by the lever and held bent,
no passive shaft).  Prints, per variant, the targets reached and the contacts per trial.
Default: RB1, RB4, LB6 and LB1+2, two trials at a time (about 5 minutes on two cores).

    .venv/bin/python examples/broncho_joystick_variants.py
    .venv/bin/python examples/broncho_joystick_variants.py --targets RB1 --time-limit 20
"""

from __future__ import annotations

import argparse

from joblib import Parallel, delayed

from cwbc.broncho import make_airway
from cwbc.broncho.navigation import JoystickParams, NavigationConfig, navigate_target
from cwbc.robot import RobotSpec

VARIANTS = {
    "default": ({}, {}),
    "steer gain 2.0": ({}, {"steer_gain": 2.0}),
    "camera 0.1 s": ({"camera_period": 0.1}, {}),
    "both": ({"camera_period": 0.1}, {"steer_gain": 2.0}),
    "insertion 8 mm/s": ({}, {"v_max": 0.008}),
    "all segments bent (the earlier body)": ({}, {"active_segments": 3}),
}


def _trial(variant: str, target: str, time_limit: float) -> tuple[str, str, bool, int]:
    nav, joy = VARIANTS[variant]
    cfg = NavigationConfig(time_limit=time_limit, joystick=JoystickParams(**joy), **nav)
    r = navigate_target(make_airway(None), RobotSpec.default(), target, "joystick", "balanced", cfg, seed=0).record
    return variant, target, bool(r["reached"]), int(r["wall_contacts"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--targets", default="RB1,RB4,LB6,LB1+2", help="comma-separated target names")
    ap.add_argument("--time-limit", type=float, default=100.0, help="simulated seconds per trial")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    targets = [t for t in a.targets.split(",") if t]
    names = {t.name for t in make_airway(None).targets}
    bad = [t for t in targets if t not in names]
    if bad or not targets:
        ap.error(f"--targets: unknown {', '.join(bad) or '(none given)'}; targets: {', '.join(sorted(names))}")
    if not a.time_limit > 0:
        ap.error(f"--time-limit must be > 0 s, got {a.time_limit}")
    runs = Parallel(n_jobs=a.jobs, batch_size=1)(delayed(_trial)(v, t, a.time_limit) for v in VARIANTS for t in targets)
    for v in VARIANTS:
        rows = [r for r in runs if r[0] == v]
        reached = [t for _, t, ok, _ in rows if ok]
        contacts = sum(c for *_, c in rows) / len(rows)
        print(
            f"{v}: reached {len(reached)}/{len(rows)} ({', '.join(reached) or 'none'}), {contacts:.1f} contacts per trial"
        )


if __name__ == "__main__":
    main()
