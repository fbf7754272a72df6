"""Where one compliant-wall trial's time goes: every contact solve timed and classed by the
body's distance to the wall, with its Newton iterations and fallbacks, against the trial's loop.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profile_compliant_trial.py [--target RUL] [--time-limit 30]

One trial of ``navigate_target`` (the nominal phantom, ``--mode``, seed ``--seed``) with
``NavigationConfig(wall="compliant")``.  Prints the first solve (it builds the shooting graph's
Jacobian), then per class of solve (body > 1 mm from the wall, within 1 mm, in contact): count,
total and median time, Jacobian evaluations per solve (Newton iterations), cold starts and
stiffness continuations.
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from cwbc import RobotSpec  # noqa: E402
from cwbc.broncho.airway import make_airway  # noqa: E402
from cwbc.broncho.navigation import NavigationConfig  # noqa: E402
from cwbc.broncho.navigation.study import navigate_target  # noqa: E402
from cwbc.plant import contact  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="RUL")
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--mode", default="joystick")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rows: list[tuple[float, float, int, int, int]] = []  # time, max penetration, Jacobians, cold, continuation
    count = {"jacobians": 0, "continuations": 0}
    solve, newton, continuation = contact.ContactRod.solve, contact.ContactRod._newton, contact.ContactRod._continuation

    def counted_newton(fun, z0, max_iter=12):
        def jac(z):
            count["jacobians"] += 1
            return fun[1](z)

        return newton((fun[0], jac), z0, max_iter)

    def counted_continuation(self, at, z0, k):
        count["continuations"] += 1
        return continuation(self, at, z0, k)

    def timed_solve(self, *a, **kw):
        j, f, c = count["jacobians"], self.fallbacks, count["continuations"]
        t = time.perf_counter()
        sol = solve(self, *a, **kw)
        rows.append(
            (
                time.perf_counter() - t,
                sol.max_penetration,
                count["jacobians"] - j,
                self.fallbacks - f,
                count["continuations"] - c,
            )
        )
        return sol

    contact.ContactRod._newton = staticmethod(counted_newton)
    contact.ContactRod._continuation = counted_continuation
    contact.ContactRod.solve = timed_solve
    cfg = NavigationConfig(wall="compliant", time_limit=args.time_limit)
    t0 = time.perf_counter()
    r = navigate_target(make_airway(None), RobotSpec.default(), args.target, args.mode, config=cfg, seed=args.seed)
    rec = r.record
    print(
        f"{args.target}: {time.perf_counter() - t0:.1f} s in all, loop {rec['wall_time_s']:.1f} s over {rec['steps']} "
        f"steps; reached {rec['reached']}, contact episodes {rec['contact_episodes']}"
    )
    a = np.array(rows)
    print(f"first solve (builds the Jacobian): {a[0, 0]:.2f} s")
    a = a[1:]
    classes = (
        ("body > 1 mm from the wall", a[:, 1] < -1e-3),
        ("within 1 mm of the wall", (a[:, 1] >= -1e-3) & (a[:, 1] < 0)),
        ("in contact", a[:, 1] >= 0),
    )
    for name, m in classes:
        b = a[m]
        if len(b):
            print(
                f"{name:26s} {len(b):5d} solves, {b[:, 0].sum():7.2f} s, median {np.median(b[:, 0]) * 1e3:7.1f} ms, "
                f"Jacobians per solve {b[:, 2].mean():.2f}, cold starts {int(b[:, 3].sum())}, "
                f"continuations {int(b[:, 4].sum())}"
            )


if __name__ == "__main__":
    main()
