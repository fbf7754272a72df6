"""MPPI step time with obstacles against free space, and against the pre-change obstacle cost.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mppi_obstacles.py [--steps N] [--rounds R]

K = 1000 samples, horizon T = 10, 30 backbone points, the controller's defaults, one core
(BLAS threads 1), float64, the Jacobian update included (the whole ``MPPI.step``).

Problems (each timed free and with its obstacles, on the same inputs):

* ``spheres`` -- the obstacles scenario (``cwbc simulate --scenario obstacles``, trial 0 of seed
  0): two spheres of 10 mm radius oscillating beside the body, known over the horizon (an
  ``ObstacleSet`` with batch shape (T,)), tracked in closed loop on the nominal plant
  (q_{k+1} = command).  "free" runs the same reference without the spheres.
* ``airway A-B s`` -- the bronchoscopy's assisted mode: the inputs of the MPPI calls of an
  assisted trial toward RB1 in the nominal phantom (tip and shape references, the route's wall
  ``MovingWall(airway.sdf_grid(route), P_t, R_t)`` in each horizon step's base frame, and the
  task manager's weights, bounds and trust region) are recorded once, then the ``--steps``
  calls from each of ``--airway-windows`` (default: from 0 s, in the trachea, and from 23 s,
  in the bronchi, where the body runs along the wall) are replayed on a fresh K = 1000
  controller, with and without the wall.

Besides the default settings, each problem is timed with the variants of
:data:`CONFIG_VARIANTS` (the second sampling iteration as it was before, and one
iteration).  Each problem is run ``--rounds`` times, the variants interleaved
in every round; the table gives the median over all timed steps of the wall time and of the
thread's CPU time (on a shared machine the wall time of a longer step includes more waiting for
a core, so compare the CPU columns there).  "pre-change" swaps in the obstacle cost that
commit d9b373a replaced (kept below, :func:`legacy_obstacle_cost` and
:func:`legacy_grid_call`; not in the library): it predicts all K T points of every backbone
point that the box of all samples cannot rule out.
Before timing, the new and the pre-change barrier are compared on every sampled set of the
spheres and airway runs (they must agree to 1e-12 relative).

Goal (issue 25): with obstacles at most 2x the free-space step.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from contextlib import contextmanager

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import cwbc  # noqa: E402
from cwbc.control import MPPI, LinearizedCost, MPPIConfig  # noqa: E402
from cwbc.control.costs import obstacle_penalty  # noqa: E402
from cwbc.geometry import GridSDF, ObstacleSet, min_expanded_sphere_distance  # noqa: E402
from cwbc.sim import get_scenario, trial_seeds  # noqa: E402
from cwbc.sim.obstacles import to_controller_obstacles  # noqa: E402


# ----------------------------------------------------------------- the pre-change implementation
def legacy_obstacle_cost(
    self: LinearizedCost, U: np.ndarray, groups: object = (), offsets: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """The obstacle cost before this change: the points that the box of all samples cannot rule
    out (per point, over the whole horizon) are predicted for all K T rollout steps (offsets, the
    guide group of the new interface, are formed first)."""
    if offsets is not None:
        U = np.ascontiguousarray(np.concatenate([U, offsets[0] + offsets[1][:, None, :]]))
    obs = self._obstacles()
    T, m, nq = self.T, self.m, self.nq
    lo, hi = U.min(axis=0), U.max(axis=0)
    c = 0.5 * (lo + hi) - self.q0
    h = 0.5 * (hi - lo)
    centers = (self.x0.reshape(-1) + c @ self.J.T).reshape(T, m, 3)
    rad = np.sqrt(((h @ np.abs(self.J).T).reshape(T, m, 3) ** 2).sum(axis=-1))
    dc = obs._signed_distance(centers)
    w = self.weights
    idx = np.flatnonzero((dc - rad <= w.clearance + w.clearance_margin).any(axis=0))
    K = U.shape[0]
    if idx.size == 0:
        return np.zeros(K)
    J3 = self.J.reshape(m, 3, nq)[idx]
    x0 = self.x0[idx]
    ms = J3.shape[0]
    Dt = np.ascontiguousarray(np.swapaxes(U, 0, 1))
    Dt -= self.q0
    X = Dt.reshape(T * K, nq) @ J3.reshape(3 * ms, nq).T
    X += x0.reshape(-1)
    if not isinstance(obs, ObstacleSet):
        dmin = obs._min_over_points(X.reshape(T, K, ms, 3))
        return obstacle_penalty(dmin, w).sum(axis=0)
    dmin = np.full((T, K), np.inf)
    if obs.n_capsules:
        np.minimum(dmin, obs._capsules_min_over_points(X.reshape(T, K, ms, 3).swapaxes(0, 1)).T, out=dmin)
    if obs.n_spheres:
        X2 = X * X
        pp = (X2[:, 0::3] + X2[:, 1::3] + X2[:, 2::3]).reshape(T, K, ms)
        cs = obs.sphere_centers
        for j in range(obs.n_spheres):
            if cs.ndim == 3:
                cj = cs[:, j, :]
                pc = np.matmul(Dt, np.einsum("mij,ti->tjm", J3, cj))
                pc += np.einsum("mi,ti->tm", x0, cj)[:, None, :]
                cc: float | np.ndarray = np.einsum("ti,ti->t", cj, cj)[:, None]
            else:
                cj = cs[j]
                pc = (Dt.reshape(T * K, nq) @ np.einsum("mij,i->jm", J3, cj)).reshape(T, K, ms)
                pc += x0 @ cj
                cc = float(cj @ cj)
            np.minimum(dmin, min_expanded_sphere_distance(pc, pp, cc, obs.sphere_radii[j]), out=dmin)
    return obstacle_penalty(dmin, w).sum(axis=0)


def legacy_grid_call(self: GridSDF, points: np.ndarray) -> np.ndarray:
    """GridSDF's trilinear lookup before this change (8 separate gathers, clip and norm)."""
    p = np.asarray(points, dtype=float)
    shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    pc = np.clip(p, self.origin, self._hi)
    outside = np.linalg.norm(p - pc, axis=1)
    g = (pc - self.origin) / self.spacing
    i = np.minimum(g.astype(np.int64), np.array(self.values.shape) - 2)
    f = g - i
    base = i @ self._strides
    sx, sy, sz = self._strides
    v = self._flat
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    c00 = v[base] * (1 - fz) + v[base + sz] * fz
    c01 = v[base + sy] * (1 - fz) + v[base + sy + sz] * fz
    c10 = v[base + sx] * (1 - fz) + v[base + sx + sz] * fz
    c11 = v[base + sx + sy] * (1 - fz) + v[base + sx + sy + sz] * fz
    c0 = c00 * (1 - fy) + c01 * fy
    c1 = c10 * (1 - fy) + c11 * fy
    return np.asarray((c0 * (1 - fx) + c1 * fx - outside).reshape(shape))


#: Obstacle variants of the controller's settings, timed beside the default: the second
#: iteration as it was before commit d6c5faf (in every step with any barred sample, all K
#: samples), and one sampling iteration (what the bronchoscopy's assisted mode runs).
CONFIG_VARIANTS: dict[str, dict] = {
    "2nd iteration as before": {"refine_trigger": "any", "refine_samples": 0},
    "iterations = 1": {"iterations": 1},
}


@contextmanager
def pre_change():
    """Swap the pre-change obstacle cost and grid lookup in (and back)."""
    oc, gc = LinearizedCost.obstacle_cost, GridSDF.__call__
    LinearizedCost.obstacle_cost = legacy_obstacle_cost  # type: ignore[method-assign]
    GridSDF.__call__ = legacy_grid_call  # type: ignore[method-assign]
    try:
        yield
    finally:
        LinearizedCost.obstacle_cost = oc  # type: ignore[method-assign]
        GridSDF.__call__ = gc  # type: ignore[method-assign]


# ----------------------------------------------------------------------------------- problems
def spheres_problem(steps: int):
    spec = cwbc.RobotSpec.default()
    scen_ss, ctrl_seed = trial_seeds(0, 1)[0]  # trial 0 of seed 0, as cwbc simulate draws it
    cfg = MPPIConfig(seed=ctrl_seed)
    T = cfg.horizon
    setup = get_scenario("obstacles").trial(spec, np.random.default_rng(scen_ss), 30.0)
    t = cfg.dt * np.arange(steps + T + 1)
    ref = setup.reference.positions(t)
    centers, radius = setup.obstacles.centers(t), setup.obstacles.radius

    def run(with_obstacles: bool, changes: dict | None = None) -> list[tuple[float, float]]:
        ctrl = MPPI(spec, dataclasses.replace(cfg, **(changes or {})))
        q = np.asarray(setup.q0, dtype=float).copy()
        times = []
        for k in range(steps):
            obs = to_controller_obstacles(centers[k + 1 : k + 1 + T], radius) if with_obstacles else None
            t0, c0 = time.perf_counter(), time.thread_time()
            q = ctrl.step(q, ref[k + 1 : k + 1 + T], obstacles=obs)
            times.append((time.perf_counter() - t0, time.thread_time() - c0))
        return times

    return spec, run


def airway_problem(steps: int, windows: tuple[float, ...]):
    """The recorded assisted trial, one replay per window: ``{name: (spec, run)}``."""
    from cwbc.broncho import make_airway
    from cwbc.broncho.navigation import MovingWall, NavigationConfig, navigate_target
    from cwbc.broncho.navigation.config import with_extension_limit

    airway = make_airway(None)
    target = "RB1"
    base_spec = cwbc.RobotSpec.default()
    dt = NavigationConfig().dt
    starts = [int(round(w / dt)) for w in windows]
    nav = NavigationConfig(time_limit=(max(starts) + steps) * dt)
    calls: list[dict] = []
    step = MPPI.step

    def recording_step(self, q, tip_ref, shape_ref=None, obstacles=None):
        calls.append(
            dict(
                q=np.array(q),
                tip_ref=np.array(tip_ref),
                shape_ref=None if shape_ref is None else np.array(shape_ref),
                P=obstacles.P.copy(),
                R=obstacles.R.copy(),
                weights=self.weights,
                bounds=self.bounds,
                max_step=self.max_step,
            )
        )
        return step(self, q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)

    MPPI.step = recording_step  # type: ignore[method-assign]
    try:
        navigate_target(airway, base_spec, target, "assisted", "balanced", nav, seed=0)
    finally:
        MPPI.step = step  # type: ignore[method-assign]
    wall = airway.sdf_grid(airway.path_to(target), spacing=nav.wall_grid_spacing)
    spec = with_extension_limit(base_spec, nav.extension_limit)
    cfg = MPPIConfig(samples=1000, horizon=nav.horizon, dt=nav.dt, seed=0)

    def replay(window: list[dict]):
        def run(with_obstacles: bool, changes: dict | None = None) -> list[tuple[float, float]]:
            ctrl = MPPI(spec, dataclasses.replace(cfg, **(changes or {})))
            times = []
            for c in window:
                ctrl.set_weights(c["weights"])
                ctrl.set_bounds(*c["bounds"])
                ctrl.set_max_step(c["max_step"])
                obs = MovingWall(wall, c["P"], c["R"]) if with_obstacles else None
                t0, c0 = time.perf_counter(), time.thread_time()
                ctrl.step(c["q"], c["tip_ref"], shape_ref=c["shape_ref"], obstacles=obs)
                times.append((time.perf_counter() - t0, time.thread_time() - c0))
            return times

        return run

    if len(calls) < max(starts) + steps:
        raise RuntimeError(f"the assisted trial ended after {len(calls)} steps; give earlier --airway-windows")
    return {
        f"airway {w:g}-{w + steps * dt:g} s": (spec, replay(calls[s0 : s0 + steps]))
        for w, s0 in zip(windows, starts, strict=True)
    }


def check_same_barrier(run) -> tuple[float, int]:
    """Run the problem once with obstacles; on every set of samples the controller evaluates
    (the guide group as offsets, formed here) compare the new and the pre-change barrier.
    Returns (max relative difference, number of samples with a barrier)."""
    worst, active = 0.0, 0
    new_cost = LinearizedCost.obstacle_cost

    def both(self, U, groups=(), offsets=None):
        nonlocal worst, active
        out = new_cost(self, U, groups, offsets)
        full = U if offsets is None else np.concatenate([U, offsets[0] + offsets[1][:, None, :]])
        old = legacy_obstacle_cost(self, np.ascontiguousarray(full))
        worst = max(worst, float(np.abs(out - old).max()) / max(float(np.abs(old).max()), 1.0))
        active += int(np.count_nonzero(old))
        return out

    LinearizedCost.obstacle_cost = both  # type: ignore[method-assign]
    try:
        run(True)
    finally:
        LinearizedCost.obstacle_cost = new_cost  # type: ignore[method-assign]
    return worst, active


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=120, help="timed steps per run (default 120)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument(
        "--airway-windows",
        type=float,
        nargs="+",
        default=[0.0, 23.0],
        help="start times (s) of the replayed windows of the assisted trial (default 0 23: the trachea, and the "
        "bronchi toward RB1 after 23 s; the trial, with the perception noise, reaches RB1 at 29.55 s)",
    )
    args = ap.parse_args()
    problems = {"spheres": spheres_problem(args.steps), **airway_problem(args.steps, tuple(args.airway_windows))}
    print(
        f"K = 1000, T = 10, 30 points, {args.steps} steps x {args.rounds} rounds per row, one core, float64, "
        f"whole MPPI.step (Jacobian update included)"
    )
    for name, (_, run) in problems.items():
        rel, active = check_same_barrier(run)
        print(
            f"{name}: new vs pre-change barrier on every step's samples: max rel. diff {rel:.1e} ({active} samples hit)"
        )
        assert rel <= 1e-12, f"{name}: the new obstacle cost differs from the pre-change one"
    print(
        f"\n{'problem':16s} {'variant':26s} {'wall median ms':>14s} {'/ free':>7s} {'CPU median ms':>13s} {'/ free':>7s}"
        f" {'wall p95 ms':>11s}"
    )
    for name, (_, run) in problems.items():
        times: dict[str, list] = {k: [] for k in ("free space", "with obstacles", *CONFIG_VARIANTS)}
        times["with obstacles, pre-change"] = []
        run(True)  # warm-up
        for _ in range(args.rounds):
            times["free space"] += run(False)
            times["with obstacles"] += run(True)
            for variant, changes in CONFIG_VARIANTS.items():
                times[variant] += run(True, changes)
            with pre_change():
                times["with obstacles, pre-change"] += run(True)
        free = np.median(np.asarray(times["free space"]), axis=0)
        for variant, ts in times.items():
            a = np.asarray(ts) * 1e3  # (steps, [wall, CPU])
            med = np.median(a, axis=0)
            print(
                f"{name:16s} {variant:26s} {med[0]:14.3f} {med[0] / (free[0] * 1e3):6.2f}x {med[1]:13.3f} "
                f"{med[1] / (free[1] * 1e3):6.2f}x {np.percentile(a[:, 0], 95):11.3f}"
            )
    print(
        f"(load average over the last minute at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; CPU = "
        f"the thread's own time, which excludes the time it waited for a core)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
