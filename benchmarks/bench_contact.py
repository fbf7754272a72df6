"""One contact solve against one free Cosserat solve (medians), measured in the same run.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_contact.py [--repeats N]

Robot: ``RobotSpec.default()`` (its gravity, coupling), ``points_per_segment`` 10, RK4 steps 2.
Wall: a torus lumen (centreline radius 0.1 m through the base, tangent to the straight body
there; lumen radius the body's + 3 mm) sampled on a 1.5 mm ``GridSDF``.  Each repeat solves a
small step of a slow bend, q_k = zero + k * 2e-5 m on segment 1's c1 (warm-started from the
last, as a navigation step is), for:

* ``contact``  -- ``ContactRod.solve`` (the body in the curved lumen: in contact);
* ``free``     -- ``ContactRod.solve`` with the wall 0.3 m away (the same shooting, no contact);
* ``cosserat`` -- ``CosseratPlant.equilibrium`` (closed-form n, 3 unknowns, SX rootfinder).

Prints the medians (ms), the contact fallbacks (cold starts / continuation) and the largest
penetration of the contact runs.
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from cwbc import RobotSpec  # noqa: E402
from cwbc.geometry import GridSDF  # noqa: E402
from cwbc.plant import ContactRod, CosseratPlant  # noqa: E402

R_C = 0.1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    spec = RobotSpec.default()
    rho = spec.plant.rod_radius + 0.003

    def torus(P: np.ndarray) -> np.ndarray:
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        out: np.ndarray = rho - np.sqrt((np.sqrt((x - R_C) ** 2 + z**2) - R_C) ** 2 + y**2)
        return out

    def wide(P: np.ndarray) -> np.ndarray:
        out: np.ndarray = 0.3 - np.linalg.norm(P[..., :2], axis=-1)
        return out

    box = ([-0.015, -0.015, -0.015], [0.11, 0.015, 0.115])
    rods = {
        "contact": ContactRod(spec, GridSDF.sample(torus, *box, 0.0015)),
        "free": ContactRod(spec, GridSDF.sample(wide, [-0.2, -0.2, -0.05], [0.2, 0.2, 0.2], 0.01)),
    }
    cosserat = CosseratPlant(spec)
    qs = [spec.zero() for _ in range(args.repeats + 1)]
    for k, q in enumerate(qs):
        q[1] = 2e-5 * k
    times: dict[str, list[float]] = {"contact": [], "free": [], "cosserat": []}
    pen = []
    for name, rod in rods.items():
        rod.solve(qs[0])  # compile and the first (cold) solve
        for q in qs[1:]:
            t0 = time.perf_counter()
            sol = rod.solve(q)
            times[name].append(time.perf_counter() - t0)
            if name == "contact":
                pen.append(sol.max_penetration)
    cosserat.equilibrium(qs[0])
    for q in qs[1:]:
        t0 = time.perf_counter()
        cosserat.equilibrium(q)
        times["cosserat"].append(time.perf_counter() - t0)
    for name, t in times.items():
        print(f"{name:9s} median {1e3 * float(np.median(t)):8.2f} ms  (n = {len(t)})")
    print(
        f"contact fallbacks {rods['contact'].fallbacks} of {rods['contact'].solves} solves; "
        f"largest penetration {1e3 * max(pen):.3f} mm"
    )


if __name__ == "__main__":
    main()
