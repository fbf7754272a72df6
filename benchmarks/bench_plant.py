"""Cosserat plant timing: one warm-started static equilibrium along a slowly moving command,
against a cold start from zero measured in the same run.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_plant.py

Target: one warm-started equilibrium (30 backbone points) in under 2 ms.
"""

from __future__ import annotations

import time

import numpy as np

import cwbc
from cwbc.plant import CosseratPlant


def main(n: int = 300) -> int:
    spec = cwbc.RobotSpec.default()
    rng = np.random.default_rng(0)
    plant = CosseratPlant(spec)
    q = rng.uniform(spec.q_min, spec.q_max) * 0.5
    plant.equilibrium(q)  # build + first solve outside the timing
    warm, cold = [], []
    for _ in range(n):
        q = spec.clip(q + 2e-4 * rng.standard_normal(spec.nq))  # a 50 Hz control step
        t0 = time.perf_counter()
        plant.apply(q, 0.02)
        plant.backbone()
        warm.append(time.perf_counter() - t0)
        fresh = CosseratPlant(spec)  # no previous solution: Newton from m0 = 0
        t0 = time.perf_counter()
        fresh.equilibrium(q)
        cold.append(time.perf_counter() - t0)
    w, c = np.median(warm) * 1e3, np.median(cold) * 1e3
    print(f"Cosserat equilibrium, {spec.n_segments * 10} points, {n} steps")
    print(
        f"  warm-started: median {w:.3f} ms, p90 {np.percentile(warm, 90) * 1e3:.3f} ms (target < 2 ms: {'ok' if w < 2 else 'MISSED'})"
    )
    print(f"  cold start:   median {c:.3f} ms, p90 {np.percentile(cold, 90) * 1e3:.3f} ms")
    print(f"  ratio cold / warm = {c / w:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
