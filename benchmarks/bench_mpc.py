"""Gradient MPC solve times, solver statuses, and the MPPI <-> MPC warm starts.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mpc.py [--duration S] [--trials N]

Problem: the paper's robot, horizon T = 10, 30 backbone points, control period 0.05 s, the
nominal plant (q_{k+1} = command), closed loop from the straight robot.

Part 1 -- solve time per configuration (model x solver, warm vs cold start) on the circle
scenario (random radius/phase per trial, same trials for every row) and on a fixed reaching
target: median and p95 of the solver call (``info.t_solve_s``), iterations, every return
status counted (failures included), tip RMSE.  The issue's target: warm-started solve
<= 20 ms median at T = 10.

Part 2 -- warm starts between the controllers on circle and obstacles: ``mppi``, ``mpc``,
``mppi+mpc`` (MPPI nominal seeded with the MPC plan) and ``mpc<-mppi`` (MPC started from the
MPPI plan): tip error, step time and MPC iterations, so each warm start can be judged.

Part 3 -- the 20 Hz budget with obstacles (issue 25): in one run, the median MPPI step in free
space (circle; the reference, measured before and after the MPC rows, the smaller of the two
medians), the median MPC solve free (circle) and with two moving spheres
(obstacles) with one clearance row per point (``clearance_rows="points"``, 600 rows) and with
the aggregated KS rows (``"ks"``, 20 rows), nonlinear and linear model, exact and Gauss-Newton
Hessian (``MPCConfig(hessian=...)``): ratios to the MPPI step (target <= 15x), min clearance, tip
RMSE and every solver status; then a clearance pressed with a large residual (where the
Gauss-Newton Hessian falls back to the exact one).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from cwbc import RobotSpec  # noqa: E402
from cwbc.control import MPPI, MPPIConfig  # noqa: E402
from cwbc.control.gradient_mpc import SUCCESS_STATUSES, GradientMPC, MPCConfig, MPCFromMPPI, MPPIFromMPC  # noqa: E402
from cwbc.sim import SimConfig, get_scenario, run_trial, trial_seeds  # noqa: E402


def _setups(spec, name, n, duration, seed=0):
    sc = get_scenario(name)
    return [sc.trial(spec, np.random.default_rng(s), duration) for s, _ in trial_seeds(seed, n)]


class _Recorder:
    """Wraps a controller (a :class:`cwbc.control.Controller` itself); records the MPC part's
    solve time and iterations per step."""

    def __init__(self, ctrl, mpc):
        self.ctrl, self.mpc = ctrl, mpc
        self.config = ctrl.config
        self.t, self.it = [], []

    @property
    def info(self):
        """The wrapped controller's info of the last step."""
        return self.ctrl.info

    def reset(self, seed=None):
        self.ctrl.reset()

    def step(self, q, tip_ref, shape_ref=None, obstacles=None):
        out = self.ctrl.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        if self.mpc is not None:
            self.t.append(self.mpc.info.t_solve_s)
            self.it.append(self.mpc.info.iterations)
        return out


def part1(spec, duration, trials):
    print("## Part 1: gradient MPC solve time (T = 10, 30 points)\n")
    print(
        "| scenario | model | solver | start | solve median (ms) | solve p95 (ms) | iterations median / max | statuses | tip RMSE (mm) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    rows = [
        ("nonlinear", "ipopt", True),
        ("nonlinear", "ipopt", False),
        ("linear", "ipopt", True),
        ("linear", "sqp", True),
        ("nonlinear", "sqp", True),
    ]
    for scen in ("circle", "reaching"):
        setups = _setups(spec, scen, trials, duration)
        for model, solver, warm in rows:
            cfg = MPCConfig(model=model, solver=solver, warm_start=warm)
            mpc = GradientMPC(spec, cfg)
            mpc.build()
            rec = _Recorder(mpc, mpc)
            rmse = []
            for s in setups:
                r = run_trial(spec, s, rec, config=SimConfig(check_reachability=False))
                rmse.append(r.metrics["tip_rmse_m"])
            t = np.array(rec.t) * 1e3
            st = ", ".join(f"{k} {v}" for k, v in sorted(mpc.status_counts.items()))
            print(
                f"| {scen} | {model} | {solver} | {'warm' if warm else 'cold'} | {np.median(t):.2f} | "
                f"{np.percentile(t, 95):.2f} | {np.median(rec.it):.0f} / {max(rec.it)} | {st} | "
                f"{np.mean(rmse) * 1e3:.3f} |",
                flush=True,
            )
    print("\nIPOPT options:", MPCConfig().solver_options())
    print("SQP options:", MPCConfig(solver="sqp").solver_options())


def part2(spec, duration, trials):
    print("\n## Part 2: warm starts between MPPI and the gradient MPC\n")
    print(
        "| scenario | controller | tip RMSE (mm) | steady mean (mm) | min clearance (mm) | step median (ms) | MPC iterations median | MPC failures |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for scen in ("circle", "obstacles"):
        setups = _setups(spec, scen, trials, duration)
        for name in ("mppi", "mpc", "mppi+mpc", "mpc<-mppi"):
            res = collections.defaultdict(list)
            its, steps = [], []
            fails = total = 0
            for i, s in enumerate(setups):
                mppi = MPPI(spec, MPPIConfig(seed=i))
                mpc = GradientMPC(spec)
                ctrl = {
                    "mppi": mppi,
                    "mpc": mpc,
                    "mppi+mpc": MPPIFromMPC(mppi, mpc),
                    "mpc<-mppi": MPCFromMPPI(mppi, mpc),
                }[name]
                rec = _Recorder(ctrl, None if name == "mppi" else mpc)
                r = run_trial(spec, s, rec, config=SimConfig(check_reachability=False))
                for k in ("tip_rmse_m", "tip_ss_mean_m", "min_clearance_m"):
                    if k in r.metrics:
                        res[k].append(r.metrics[k])
                steps.append(r.arrays["step_time"])
                its += rec.it
                fails += sum(v for k, v in mpc.status_counts.items() if k not in SUCCESS_STATUSES)
                total += sum(mpc.status_counts.values())
            clr = f"{np.min(res['min_clearance_m']) * 1e3:.2f}" if res["min_clearance_m"] else "-"
            it = f"{np.median(its):.0f}" if its else "-"
            print(
                f"| {scen} | {name} | {np.mean(res['tip_rmse_m']) * 1e3:.3f} | {np.mean(res['tip_ss_mean_m']) * 1e3:.3f} | "
                f"{clr} | {np.median(np.concatenate(steps)) * 1e3:.2f} | {it} | {fails}/{total if name != 'mppi' else 0} |",
                flush=True,
            )


def part3(spec, duration, trials):
    print("\n## Part 3: gradient MPC with obstacles against the free-space MPPI step\n")
    circle = _setups(spec, "circle", trials, duration)
    obstacles = _setups(spec, "obstacles", trials, duration)

    def mppi_step_ms():
        steps = []
        for i, s in enumerate(circle):
            r = run_trial(spec, s, MPPI(spec, MPPIConfig(seed=i)), config=SimConfig(check_reachability=False))
            steps.append(r.arrays["step_time"])
        return float(np.median(np.concatenate(steps))) * 1e3

    # the reference is measured before and after the MPC rows; the ratios use the smaller of
    # the two medians (a load spike during one measurement does not flatter the MPC)
    t_first = mppi_step_ms()
    rows = []
    cases = [
        (scen, model, hess, rows_kind)
        for model in ("nonlinear", "linear")
        for hess in ("exact", "gauss-newton")
        for scen, rows_kind in (("circle", "points"), ("obstacles", "points"), ("obstacles", "ks"))
    ]
    for scen, model, hess, rows_kind in cases:
        setups = circle if scen == "circle" else obstacles
        mpc = GradientMPC(spec, MPCConfig(model=model, clearance_rows=rows_kind, hessian=hess))
        mpc.build(n_spheres=2 if scen == "obstacles" else 0)
        rec = _Recorder(mpc, mpc)
        rmse, clr = [], []
        for s in setups:
            mpc.reset()
            r = run_trial(spec, s, rec, config=SimConfig(check_reachability=False))
            rmse.append(r.metrics["tip_rmse_m"])
            if "min_clearance_m" in r.metrics:
                clr.append(r.metrics["min_clearance_m"])
        t = np.array(rec.t) * 1e3
        st = ", ".join(f"{k} {v}" for k, v in sorted(mpc.status_counts.items()))
        if hess != "exact":
            st += f" ({mpc.exact_fallbacks} exact-Hessian fallbacks)"
        c = f"{min(clr) * 1e3:.2f}" if clr else "-"
        rows.append(
            (
                np.median(t),
                f"| {scen} | {model} | {hess} | {rows_kind if scen != 'circle' else '-'} | {np.median(t):.2f} | {{ratio}} | "
                f"{np.percentile(t, 95):.2f} | {np.median(rec.it):.0f} | {c} | {np.mean(rmse) * 1e3:.3f} | {st} |",
            )
        )
    t_last = mppi_step_ms()
    t_mppi = min(t_first, t_last)
    print(
        f"free-space MPPI step median: {t_first:.2f} ms before and {t_last:.2f} ms after the MPC rows "
        f"(circle, {trials} x {duration:g} s); ratios to {t_mppi:.2f} ms\n"
    )
    print(
        "| scenario | model | Hessian | clearance rows | solve median (ms) | / MPPI step | solve p95 (ms) | iterations median | min clearance (mm) | tip RMSE (mm) | statuses |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for med, line in rows:
        print(line.replace("{ratio}", f"{med / t_mppi:.1f}x"))


def part3_pressed(spec):
    """A clearance pressed with a large residual: a reference circle (radius 10 mm around
    (40, 0, 130) mm) passing 5-15 mm from the surface of a sphere, inside the 21 mm clearance;
    12 closed-loop steps, exact model, KS rows, exact vs Gauss-Newton Hessian."""
    from cwbc.control import ObstacleSet

    c0 = np.array([[0.03, 0.0, 0.115], [-0.02, 0.04, 0.1]])
    c = np.linspace(c0, c0 + [[0.005, 0.005, 0.0], [0.0, -0.005, 0.0]], 10)
    obs = ObstacleSet(sphere_centers=c, sphere_radii=[0.01, 0.01])
    print("\npressed clearance (12 steps, exact model, KS rows):\n")
    print("| Hessian | solve median (ms) | iterations per step | exact-Hessian fallbacks | statuses |")
    print("|---|---|---|---|---|")
    for hess in ("exact", "gauss-newton"):
        mpc = GradientMPC(spec, MPCConfig(clearance_rows="ks", hessian=hess))
        mpc.build(n_spheres=2)
        q, its = spec.zero(), []
        for k in range(12):
            ref = np.array([0.04, 0.0, 0.13]) + 0.01 * np.array([np.cos(0.3 * k), np.sin(0.3 * k), 0.0])
            q = mpc.step(q, ref, obstacles=obs)
            its.append(mpc.info.iterations)
        st = ", ".join(f"{k} {v}" for k, v in sorted(mpc.status_counts.items()))
        print(
            f"| {hess} | {np.median(mpc.solve_times) * 1e3:.1f} | {' '.join(map(str, its))} | {mpc.exact_fallbacks} | {st} |",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per trial (default 3)")
    ap.add_argument("--trials", type=int, default=2, help="trials per scenario (default 2)")
    ap.add_argument("--part", choices=["1", "2", "3", "all"], default="all")
    args = ap.parse_args()
    spec = RobotSpec.default()
    print(
        f"# bench_mpc ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
        f"{os.getloadavg()[0]:.1f}; {time.strftime('%Y-%m-%d %H:%M')})\n"
    )
    if args.part in ("1", "all"):
        part1(spec, args.duration, args.trials)
    if args.part in ("2", "all"):
        part2(spec, args.duration, args.trials)
    if args.part in ("3", "all"):
        part3(spec, args.duration, args.trials)
        part3_pressed(spec)


if __name__ == "__main__":
    main()
