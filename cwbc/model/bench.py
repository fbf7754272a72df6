"""Timing of the backbone models and Jacobians (used by ``cwbc bench model`` and
``benchmarks/bench_model.py``).  Medians over repeats, on whatever cores numpy uses
(run with ``OMP_NUM_THREADS=1`` etc. for one core)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..robot import RobotSpec
from .jacobian import central_jacobian, exact_jacobian
from .kinematics import backbone
from .symbolic import compile_model

__all__ = ["median_time", "benchmark_model"]


def median_time(fn: Callable[[], object], repeats: int = 50, warmup: int = 3) -> tuple[float, float]:
    """Median and 90th percentile wall time of ``fn()`` in seconds."""
    for _ in range(warmup):
        fn()
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts)), float(np.percentile(ts, 90))


def benchmark_model(
    spec: RobotSpec | None = None, points_per_segment: int = 10, repeats: int = 30, seed: int = 0
) -> list[dict[str, Any]]:
    """Time the closed form (1 / 1,000 / 10,000 configurations), the ODE at ds = 1e-3 and the
    central / exact / compiled-exact Jacobian of one configuration.

    Returns rows ``{"case", "batch", "median_ms", "p90_ms", "target_ms"}`` (target None when
    the project sets none).
    """

    spec = spec or RobotSpec.default()
    rng = np.random.default_rng(seed)
    q = rng.uniform(spec.q_min, spec.q_max, size=(10_000, spec.nq))
    pps = points_per_segment
    m = spec.n_segments * pps
    rows = []

    def add(case: str, batch: int, fn: Callable[[], object], target: float | None = None, reps: int = repeats) -> None:
        med, p90 = median_time(fn, reps)
        rows.append({"case": case, "batch": batch, "median_ms": med * 1e3, "p90_ms": p90 * 1e3, "target_ms": target})

    for n in (1, 1_000, 10_000):
        target = 20.0 if n == 10_000 else None
        add(f"closed-form backbone ({m} points)", n, functools.partial(backbone, spec, q[:n], pps), target)
    add(f"ODE backbone ds=1e-3 ({m} points)", 1, lambda: backbone(spec, q[0], pps, method="ode"))
    add(f"ODE backbone ds=1e-3 ({m} points)", 1_000, lambda: backbone(spec, q[:1000], pps, method="ode"), reps=5)
    jac = f"Jacobian ({3 * m} x {spec.nq})"
    add(f"{jac} central, batch of {2 * spec.nq}", 1, lambda: central_jacobian(spec, q[0], pps), 0.3)
    add(f"{jac} exact (CasADi SX)", 1, lambda: exact_jacobian(spec, q[0], pps), 0.3)
    compile_model(spec, pps)  # compile outside the timing
    add(f"{jac} exact (CasADi, compiled C)", 1, lambda: exact_jacobian(spec, q[0], pps, compiled=True), 0.3)
    add(f"{jac} central", 1_000, lambda: central_jacobian(spec, q[:1000], pps), reps=5)
    add(f"{jac} exact (CasADi, compiled C)", 1_000, lambda: exact_jacobian(spec, q[:1000], pps, compiled=True), reps=5)
    return rows
