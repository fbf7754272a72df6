"""MPPI step time against the targets and against pytorch_mppi on the same problem.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mppi.py [--steps N]

Problem: the paper's robot, K = 1000 samples, horizon T = 10, 30 backbone points, the circle
reference (r = 0.04 m at z = 0.13 m, period 4 s, control period 0.05 s) tracked in closed
loop from the straight robot on the nominal plant (q_{k+1} = command).  Everything on one core
(BLAS threads 1, ``torch.set_num_threads(1)``), float64.

Rows:
* ``cwbc MPPI`` -- our controller with its defaults, the Jacobian update (one batch of
  1 + 2 nq backbones) included; also the same time without the Jacobian update.
* ``cwbc MPPI, plain`` -- our controller with ``lq_guide = 0`` (samples around the shifted
  plan only: the algorithm pytorch_mppi implements).
* ``pytorch_mppi`` -- ``pytorch_mppi.MPPI`` (Williams et al. 2017, algorithm 2) with the same
  first-order dynamics ``x' = x + J (u - q)`` (state ``[x (3m), q (nq), u - q (nq)]``), the same
  running, terminal and posture costs, the same K, T, lambda, noise scale and actuation bounds;
  its control-cost term is switched off because our objective has none (with an absolute
  actuation as the action it would penalize the distance from q = 0).  Its Jacobian comes from
  the same batch model, timed apart and added in the "+ Jacobian" column.  The cost functions
  are checked against each other on pytorch_mppi's own samples before timing.

Targets (issue): one step <= 1 ms median without and <= 1.5 ms with the Jacobian update,
at least 3x faster than pytorch_mppi.
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import cwbc  # noqa: E402
from cwbc.control import MPPI, CostWeights, MPPIConfig  # noqa: E402
from cwbc.control.costs import tip_nullspace_projector  # noqa: E402

R, Z, PERIOD, DT = 0.04, 0.13, 4.0, 0.05


def circle(t: np.ndarray) -> np.ndarray:
    w = 2 * np.pi / PERIOD
    return np.stack([R * np.cos(w * t), R * np.sin(w * t), np.full_like(t, Z)], axis=-1)


def refs(k: int, T: int) -> np.ndarray:
    return circle((k + 1 + np.arange(T)) * DT)


def summarize(times: list[float]) -> tuple[float, float]:
    a = np.asarray(times) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def run_ours(spec, cfg, weights, steps, warmup):
    ctrl = MPPI(spec, cfg, weights)
    q = spec.zero()
    t_all, t_nojac, errs = [], [], []
    for k in range(steps + warmup):
        ref = refs(k, cfg.horizon)
        t0 = time.perf_counter()
        q = ctrl.step(q, ref)
        dt = time.perf_counter() - t0
        if k >= warmup:
            t_all.append(dt)
            t_nojac.append(dt - ctrl.info.t_jacobian_s)
        errs.append(np.linalg.norm(cwbc.tip(spec, q) - ref[0]))
    return t_all, t_nojac, np.asarray(errs)


def run_ours_obstacles(spec, cfg, weights, steps, warmup):
    from cwbc.control import ObstacleSet

    ctrl = MPPI(spec, cfg, weights)
    q = spec.zero()
    times = []
    for k in range(steps + warmup):
        t = (k + 1 + np.arange(cfg.horizon)) * DT
        a = np.stack([0.035 * np.cos(0.8 * t), 0.035 * np.sin(0.8 * t), np.full_like(t, 0.07)], -1)
        b = np.stack([-0.08 + 0.01 * np.sin(1.3 * t), 0.01 * np.cos(1.3 * t), np.full_like(t, 0.12)], -1)
        obs = ObstacleSet.moving_spheres(np.stack([a, b], axis=1), [0.008, 0.01])
        t0 = time.perf_counter()
        q = ctrl.step(q, refs(k, cfg.horizon), obstacles=obs)
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def make_torch_problem(spec, cfg, weights, dtype_name):
    import torch
    from pytorch_mppi import MPPI as TorchMPPI

    torch.set_num_threads(1)
    dtype = getattr(torch, dtype_name)
    nq, T = spec.nq, cfg.horizon
    m = spec.n_segments * cfg.points_per_segment
    nx = 3 * m + 2 * nq
    sigma = cfg.sigma_vector(spec)
    ctx: dict = {}
    w = weights
    ws = w.w_shape / m

    def dynamics(state, u, t):
        x = state[:, : 3 * m]
        q = state[:, 3 * m : 3 * m + nq]
        dq = u - q
        return torch.cat([x + dq @ ctx["Jt"], u, dq], dim=1)

    def running_cost(state, u, t):
        x = state[:, : 3 * m]
        dq = state[:, 3 * m + nq :]
        e = x[:, 3 * m - 3 :] - ctx["ref"][t]
        r = x - ctx["x_ref"]
        p = (u - ctx["q_rest"]) @ ctx["Pt"]
        return w.w_tip * (e * e).sum(1) + ws * (r * r).sum(1) + w.w_u * (dq * dq).sum(1) + w.w_posture * (p * p).sum(1)

    def terminal(states, actions):
        e = states[..., -1, 3 * m - 3 : 3 * m] - ctx["ref"][-1]
        return w.w_term * (e * e).sum(-1)

    ctrl = TorchMPPI(
        dynamics,
        running_cost,
        nx,
        noise_sigma=torch.diag(torch.tensor(sigma**2, dtype=dtype)),
        num_samples=cfg.samples,
        horizon=T,
        lambda_=cfg.temperature,
        u_min=torch.tensor(spec.q_min, dtype=dtype),
        u_max=torch.tensor(spec.q_max, dtype=dtype),
        U_init=torch.zeros(T, nq, dtype=dtype),
        u_init=torch.zeros(nq, dtype=dtype),
        step_dependent_dynamics=True,
        terminal_state_cost=terminal,
    )
    ctrl._compute_action_cost = lambda noise: torch.zeros_like(noise)  # no control-cost term (see docstring)

    def set_step(q, x0, J, ref):
        ctx["Jt"] = torch.tensor(J.T, dtype=dtype)
        ctx["ref"] = torch.tensor(ref, dtype=dtype)
        ctx["x_ref"] = torch.tensor(x0.reshape(-1), dtype=dtype)  # shape regularization: current backbone
        ctx["q_rest"] = torch.tensor(0.5 * (spec.q_min + spec.q_max), dtype=dtype)
        ctx["Pt"] = torch.tensor(tip_nullspace_projector(J[-3:]).T, dtype=dtype)
        ctrl.u_init = torch.tensor(q, dtype=dtype)  # hold the current actuation at the end of the plan
        state = torch.tensor(np.concatenate([x0.reshape(-1), q, np.zeros(nq)]), dtype=dtype)
        return state

    return torch, ctrl, set_step


def check_same_cost(spec, cfg, weights, torch, tctrl, set_step, model):
    """pytorch_mppi's total cost of its own samples vs our LinearizedCost on the same samples."""
    from cwbc.control import LinearizedCost

    q = cwbc.RobotSpec.default().zero() + 1e-3
    x0, J = model(q)
    ref = refs(3, cfg.horizon)
    state = set_step(q, x0, J, ref)
    tctrl.command(state)
    U = tctrl.perturbed_action.double().numpy()
    theirs = tctrl.cost_total.double().numpy()
    cost = LinearizedCost(U.shape[0], cfg.horizon, spec.nq, spec.n_segments * cfg.points_per_segment)
    cost.update(J, x0, q, ref, weights, q_rest=0.5 * (spec.q_min + spec.q_max))
    ours = cost(np.ascontiguousarray(U)).copy()
    return float(np.max(np.abs(theirs - ours)) / np.max(np.abs(ours)))


def run_torch(spec, cfg, weights, steps, warmup, dtype_name, model):
    torch, tctrl, set_step = make_torch_problem(spec, cfg, weights, dtype_name)
    rel = check_same_cost(spec, cfg, weights, torch, tctrl, set_step, model) if dtype_name == "float64" else None
    torch_, tctrl, set_step = make_torch_problem(spec, cfg, weights, dtype_name)  # fresh controller
    q = spec.zero()
    t_solve, t_jac, errs = [], [], []
    for k in range(steps + warmup):
        ref = refs(k, cfg.horizon)
        t0 = time.perf_counter()
        x0, J = model(q)
        t1 = time.perf_counter()
        state = set_step(q, x0, J, ref)
        u = tctrl.command(state)
        q = np.clip(u.double().numpy(), spec.q_min, spec.q_max)
        t2 = time.perf_counter()
        if k >= warmup:
            t_jac.append(t1 - t0)
            t_solve.append(t2 - t1)
        errs.append(np.linalg.norm(cwbc.tip(spec, q) - ref[0]))
    return t_solve, t_jac, np.asarray(errs), rel


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=400, help="timed steps per controller (default 400)")
    ap.add_argument("--warmup", type=int, default=20, help="untimed steps first (default 20)")
    args = ap.parse_args()
    spec = cwbc.RobotSpec.default()
    cfg = MPPIConfig(seed=0, dt=DT)
    weights = CostWeights()
    settle = int(round(1.0 / DT))

    def errs_txt(e):
        return f"{np.sqrt(np.mean(e**2)) * 1e3:8.3f} {e[settle:].mean() * 1e3:8.3f}"

    print(
        f"robot {spec.name}, K = {cfg.samples}, T = {cfg.horizon}, m = {spec.n_segments * cfg.points_per_segment}"
        f" points, circle r = {R} m, period {PERIOD} s, dt = {DT} s, one core, float64"
    )
    print(f"{'controller':44s} {'median ms':>9s} {'p95 ms':>8s} {'+Jac med':>9s} {'RMSE mm':>8s} {'ss mm':>8s}")
    t_all, t_nojac, e = run_ours(spec, cfg, weights, args.steps, args.warmup)
    ours_med, ours_p95 = summarize(t_nojac)
    ours_all_med, ours_all_p95 = summarize(t_all)
    print(f"{'cwbc MPPI (defaults)':44s} {ours_med:9.3f} {ours_p95:8.3f} {ours_all_med:9.3f} {errs_txt(e)}")
    t_all_p, t_nojac_p, e_p = run_ours(spec, cfg.replace(lq_guide=0.0), weights, args.steps, args.warmup)
    plain_med, plain_p95 = summarize(t_nojac_p)
    plain_all_med, _ = summarize(t_all_p)
    print(
        f"{'cwbc MPPI, plain (lq_guide = 0)':44s} {plain_med:9.3f} {plain_p95:8.3f} {plain_all_med:9.3f} {errs_txt(e_p)}"
    )
    print(
        f"targets: step <= 1 ms median without the Jacobian update -> "
        f"{'ok' if ours_med <= 1.0 else 'MISSED'} ({ours_med:.3f} ms); <= 1.5 ms with it -> "
        f"{'ok' if ours_all_med <= 1.5 else 'MISSED'} ({ours_all_med:.3f} ms)"
    )

    # the same loop with two spheres moving near the body (the obstacle term forms predicted points)
    t_obs = run_ours_obstacles(spec, cfg, weights, min(args.steps, 200), args.warmup)
    obs_med, obs_p95 = summarize(t_obs)
    print(f"{'cwbc MPPI + 2 moving spheres (info)':44s} {'':9s} {'':8s} {obs_med:9.3f}   (p95 {obs_p95:.3f} ms)")

    model = MPPI(spec, cfg)._model
    try:
        import pytorch_mppi  # noqa: F401
    except ImportError as exc:
        print(
            f"pytorch_mppi not available ({exc}); install it with `.venv/bin/pip install pytorch-mppi` "
            f"(needs arm-pytorch-utilities and pytorch-seed; it uses the installed torch)"
        )
        return 0
    import torch

    results = {}
    for dtype_name in ("float64", "float32"):
        t_solve, t_jac, e_t, rel = run_torch(spec, cfg, weights, args.steps, args.warmup, dtype_name, model)
        med, p95 = summarize(t_solve)
        jmed, _ = summarize(np.asarray(t_solve) + np.asarray(t_jac))
        results[dtype_name] = (med, jmed)
        label = f"pytorch_mppi {pytorch_mppi_version()} (torch {torch.__version__}, {dtype_name})"
        print(f"{label:44s} {med:9.3f} {p95:8.3f} {jmed:9.3f} {errs_txt(e_t)}")
        if rel is not None:
            print(f"  same-cost check: max |cost_pytorch_mppi - cost_cwbc| / max cost = {rel:.2e} on its own samples")
    med64, jmed64 = results["float64"]
    print(
        f"ratio pytorch_mppi (float64) / cwbc MPPI: {med64 / ours_med:.1f}x without the Jacobian update, "
        f"{jmed64 / ours_all_med:.1f}x with it; against cwbc plain MPPI {med64 / plain_med:.1f}x "
        f"(goal >= 3x: {'ok' if med64 / ours_med >= 3 else 'MISSED'})"
    )
    med32, _ = results["float32"]
    print(f"ratio pytorch_mppi (float32) / cwbc MPPI (float64): {med32 / ours_med:.1f}x")
    return 0


def pytorch_mppi_version() -> str:
    try:
        from importlib.metadata import version

        return version("pytorch-mppi")
    except Exception:  # pragma: no cover
        return "?"


if __name__ == "__main__":
    raise SystemExit(main())
