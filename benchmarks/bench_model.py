"""Backbone model and Jacobian timings (medians) against the project's targets.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_model.py

Targets on one core: closed-form backbone of 10,000 configurations (30 points) < 20 ms;
one full 90 x 9 Jacobian < 0.3 ms by either method.  Also prints the ratio of the central
and exact Jacobians measured side by side in this run.
"""

from __future__ import annotations

import os
import sys

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

from cwbc.model.bench import benchmark_model  # noqa: E402


def main() -> int:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 50
    rows = benchmark_model(repeats=repeats)
    print(f"{'case':55s} {'batch':>7s} {'median ms':>10s} {'p90 ms':>9s} {'target':>7s}")
    for r in rows:
        tgt = "" if r["target_ms"] is None else f"<{r['target_ms']:g}"
        flag = "" if r["target_ms"] is None else ("ok" if r["median_ms"] <= r["target_ms"] else "MISSED")
        print(f"{r['case']:55s} {r['batch']:7d} {r['median_ms']:10.4f} {r['p90_ms']:9.4f} {tgt:>7s} {flag}")
    by = {(r["case"], r["batch"]): r["median_ms"] for r in rows}
    central = next(v for (c, b), v in by.items() if "central, batch" in c and b == 1)
    exact = next(v for (c, b), v in by.items() if "SX" in c and b == 1)
    compiled = next(v for (c, b), v in by.items() if "compiled" in c and b == 1)
    print(f"ratio central / exact (SX) = {central / exact:.2f}, central / exact (compiled) = {central / compiled:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
