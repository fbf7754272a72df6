"""MPPI planning with the learned hybrid model against planning with the kinematic model, one run,
one core; and what the fast path costs in accuracy.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_learned.py \\
        --model results/learn/model [--test results/learn/test.npz] [--steps 40] [--rounds 3]

Problem (as benchmarks/bench_mppi.py): the paper's robot, K = 1000 samples, horizon T = 10,
30 backbone points, the circle reference (r = 0.04 m at z = 0.13 m, period 4 s, control period
0.05 s) tracked in closed loop from the straight robot (q_{k+1} = command).  Everything on one
core (BLAS threads 1, ``torch.set_num_threads(1)``), float64 backbones.

Rows (each its own closed loop; the rows take turns, ``--rounds`` times ``--steps`` steps each,
so all see the same machine load):

* ``kinematic`` -- MPPI with the kinematic model (the reference of the ratios);
* ``torch HybridModel`` -- MPPI with the torch model: one batch of 1 + 2 nq backbones per step
  (central differences), what ``--model`` gives today;
* ``FastHybrid, drop-in`` -- the same MPPI with :class:`cwbc.learn.FastHybrid` as the model
  (the same batch of 1 + 2 nq backbones, through the compiled kernel);
* ``FastHybrid, backbone_and_jacobian`` -- MPPI whose model update calls
  ``model.backbone_and_jacobian(q, pps)`` (backbone and forward-mode Jacobian at q in one
  integration) when the model has it: the change proposed for ``MPPI._model``, applied here by
  a subclass; with the default float32 tangent products, and with float64 ones
  (``jacobian_precision="float64"``, the exact derivative to round-off).

Times: the median step, in thread CPU time (robust to other processes on a shared machine) and
in wall time, and the model update alone (``info.t_jacobian_s``, wall).  Goal (issue 21):
the learned model's step <= 3x the kinematic one.

The model update alone at one q (CPU time) by each means, with the CasADi export of
:mod:`cwbc.learn.export` (naive mode, evaluated by CasADi's virtual machine) for comparison.

Accuracy: FastHybrid's backbones against the torch model's on the held-out set (``--test``) and
both models' mean backbone error against its plant data; at 20 random q inside the limits, the
Jacobians (FastHybrid float32 and float64 tangents, torch central differences) against torch
autograd (the exact derivative).
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cwbc.control import MPPI, MPPIConfig  # noqa: E402
from cwbc.learn import FastHybrid, HybridModel, load_dataset  # noqa: E402

R, Z, PERIOD, DT = 0.04, 0.13, 4.0, 0.05


def refs(k: int, T: int) -> np.ndarray:
    t = (k + 1 + np.arange(T)) * DT
    w = 2 * np.pi / PERIOD
    return np.stack([R * np.cos(w * t), R * np.sin(w * t), np.full_like(t, Z)], axis=-1)


class LinearizingMPPI(MPPI):
    """MPPI with the proposed model update: ``backbone_and_jacobian`` when the model has it."""

    def _model(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fn = getattr(self.model, "backbone_and_jacobian", None)
        if fn is not None:
            x0, J = fn(q, self.pps)
            return x0, J
        return super()._model(q)


class Loop:
    def __init__(self, name: str, ctrl: MPPI, spec) -> None:
        self.name, self.ctrl, self.q, self.k = name, ctrl, spec.zero(), 0
        self.cpu: list[float] = []
        self.wall: list[float] = []
        self.model: list[float] = []

    def run(self, steps: int, warmup: int) -> None:
        T = self.ctrl.config.horizon
        for i in range(steps + warmup):
            ref = refs(self.k, T)
            c0, w0 = time.thread_time(), time.perf_counter()
            self.q = self.ctrl.step(self.q, ref)
            c1, w1 = time.thread_time(), time.perf_counter()
            self.k += 1
            if i >= warmup:
                self.cpu.append(c1 - c0)
                self.wall.append(w1 - w0)
                self.model.append(self.ctrl.info.t_jacobian_s)


def accuracy(model: HybridModel, fast32: FastHybrid, fast64: FastHybrid, test: str | None) -> None:
    spec = model.spec
    if test:
        data = load_dataset(test)
        pps = data.points_per_segment
        x_t = model.backbone(data.q, pps)
        x_f = fast32.backbone(data.q, pps)
        e_t = np.linalg.norm(x_t - data.backbone, axis=-1).mean()
        e_f = np.linalg.norm(x_f - data.backbone, axis=-1).mean()
        print(f"held-out set {test}: {len(data.q)} samples, {pps} points per segment")
        print(f"  max |FastHybrid - torch| backbone: {np.abs(x_f - x_t).max():.2e} m")
        print(f"  mean backbone error vs the plant: torch {e_t * 1e3:.4f} mm, FastHybrid {e_f * 1e3:.4f} mm")
    qs = np.random.default_rng(0).uniform(spec.q_min, spec.q_max, (20, spec.nq))
    J_ex = np.stack([model.autograd_jacobian(q) for q in qs])
    scale = np.abs(J_ex).max()
    rows = [
        ("FastHybrid, float32 tangents", fast32.jacobian(qs)),
        ("FastHybrid, float64 tangents", fast64.jacobian(qs)),
        ("torch central differences (MPPI today)", model.jacobian(qs)),
    ]
    print(f"Jacobian vs torch autograd at 20 random q (largest entry {scale:.2f} m/m):")
    for name, J in rows:
        print(f"  {name:40s} max abs diff {np.abs(J - J_ex).max():.2e}  relative {np.abs(J - J_ex).max() / scale:.1e}")


def cpu_median(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.thread_time()
        fn()
        ts.append(time.thread_time() - t0)
    return float(np.median(ts))


def model_update_times(model: HybridModel, fast: FastHybrid, fast64: FastHybrid) -> None:
    """CPU time of one model update (backbone and Jacobian at one q) by each means, and the
    CasADi export of :mod:`cwbc.learn.export` (naive mode, CasADi's virtual machine)."""
    from cwbc.learn.export import export_symbolic

    spec = model.spec
    q = np.random.default_rng(1).uniform(spec.q_min, spec.q_max)
    batch = q + np.concatenate([np.zeros((1, spec.nq)), np.eye(spec.nq), -np.eye(spec.nq)]) * 1e-6
    sym = export_symbolic(model)
    rows = [
        ("torch HybridModel, 1 + 2 nq backbones", lambda: model.backbone(batch), 5),
        ("FastHybrid, 1 + 2 nq backbones", lambda: fast.backbone(batch), 20),
        ("FastHybrid f64, backbone_and_jacobian", lambda: fast64.backbone_and_jacobian(q), 20),
        ("FastHybrid, backbone_and_jacobian", lambda: fast.backbone_and_jacobian(q), 20),
        ("CasADi export (MX VM), backbone", lambda: sym.backbone(q), 5),
        ("CasADi export (MX VM), exact Jacobian", lambda: sym.jacobian(q), 5),
    ]
    print("model update at one q (CPU ms, median):")
    for name, fn, reps in rows:
        print(f"  {name:40s} {cpu_median(fn, reps) * 1e3:8.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="trained model folder (cwbc train-residual --out)")
    ap.add_argument("--test", default=None, help="held-out dataset (.npz) for the accuracy check")
    ap.add_argument("--steps", type=int, default=40, help="timed steps per row and round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the rows taking turns")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps per row and round")
    args = ap.parse_args()
    torch.set_num_threads(1)

    model = HybridModel.load(args.model)
    spec = model.spec
    t0 = time.perf_counter()
    fast = FastHybrid(model)
    t_build = time.perf_counter() - t0
    fast64 = FastHybrid(model, jacobian_precision="float64")
    print(
        f"model {args.model}: hidden {list(model.config.hidden)}, solver {model.config.solver}, "
        f"ds {model.config.ds} m; FastHybrid backend {fast.backend} (built in {t_build:.2f} s), "
        f"float32 weights {fast.float32_weights}"
    )
    cfg = MPPIConfig(points_per_segment=model.points_per_segment)
    print(f"MPPI K = {cfg.samples}, T = {cfg.horizon}, {spec.n_segments * cfg.points_per_segment} points; one core")
    loops = [
        Loop("kinematic", MPPI(spec, cfg), spec),
        Loop("torch HybridModel", MPPI(spec, cfg, model=model), spec),
        Loop("FastHybrid, drop-in", MPPI(spec, cfg, model=fast), spec),
        Loop("FastHybrid f64, backbone_and_jacobian", LinearizingMPPI(spec, cfg, model=fast64), spec),
        Loop("FastHybrid, backbone_and_jacobian", LinearizingMPPI(spec, cfg, model=fast), spec),
    ]
    for _ in range(args.rounds):
        for lp in loops:
            # the torch row is ~50x slower: fewer steps keep the run short, the median is as good
            lp.run(max(5, args.steps // 4) if lp.name.startswith("torch") else args.steps, args.warmup)

    ref_cpu = float(np.median(loops[0].cpu))
    ref_wall = float(np.median(loops[0].wall))
    print(f"\n{'row':38s} {'steps':>5s} {'CPU ms':>8s} {'ratio':>6s} {'wall ms':>8s} {'ratio':>6s} {'model ms':>9s}")
    for lp in loops:
        c, w = float(np.median(lp.cpu)), float(np.median(lp.wall))
        print(
            f"{lp.name:38s} {len(lp.cpu):5d} {c * 1e3:8.3f} {c / ref_cpu:6.2f} {w * 1e3:8.3f} {w / ref_wall:6.2f} "
            f"{np.median(lp.model) * 1e3:9.3f}"
        )
    best = float(np.median(loops[-1].cpu)) / ref_cpu
    print(
        f"\ngoal: learned-model step <= 3x the kinematic one (CPU time): {best:.2f}x -> {'met' if best <= 3 else 'NOT met'}"
    )
    tip_err = [np.linalg.norm(fast.tip(lp.q) - refs(lp.k - 1, 1)[0]) for lp in loops[1:]]
    print(
        "final tip error of the learned-model loops (model's own tip vs reference): "
        + ", ".join(f"{e * 1e3:.2f} mm" for e in tip_err)
    )
    print()
    model_update_times(model, fast, fast64)
    print()
    accuracy(model, fast, fast64, args.test)


if __name__ == "__main__":
    main()
