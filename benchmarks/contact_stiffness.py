"""How deep the contact rod sinks into the wall at the loads the tendons make, per stiffness.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/contact_stiffness.py

Robot: ``RobotSpec.default()`` without gravity.  Two walls, exact CasADi distances (no grid):

* ``tube``  -- the straight body pushed into a torus lumen (centreline radius 0.1 m, lumen
  radius the body's + 0.5 mm): the wall bends the whole body to 10 1/m;
* ``bend``  -- the distal segment fully bent by its tendons (c1 = 15 mm: 40 1/m, the largest
  curvature the limits allow) inside a straight lumen of radius the body's + 2 mm: the wall
  holds it nearly straight, the largest load the tendons can put on it.

Per stiffness k: the largest penetration along the body (tip excluded) and at the tip (mm), the
largest wall force per unit length (N/m), the cold solve's time (continuation included) and the
Winkler length (4 EI / k)^(1/4) (mm).
"""

from __future__ import annotations

import dataclasses
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from cwbc import RobotSpec  # noqa: E402
from cwbc.plant import ContactRod  # noqa: E402


def _field(value: ca.MX, x: ca.MX, name: str) -> ca.Function:
    return ca.Function(name, [x], [value, ca.gradient(value, x)])


def main() -> None:
    spec = RobotSpec.default()
    spec = dataclasses.replace(spec, plant=dataclasses.replace(spec.plant, gravity=(0.0, 0.0, 0.0)))
    r = spec.plant.rod_radius
    x = ca.MX.sym("x", 3)
    ring = ca.sqrt((x[0] - 0.1) ** 2 + x[2] ** 2)
    walls = {
        "tube": (_field(r + 5e-4 - ca.sqrt((ring - 0.1) ** 2 + x[1] ** 2 + 1e-18), x, "torus"), spec.zero()),
        "bend": (_field(r + 2e-3 - ca.sqrt(x[0] ** 2 + x[1] ** 2 + 1e-18), x, "cylinder"), spec.zero()),
    }
    walls["bend"][1][7] = 0.015
    EI = spec.plant.youngs_modulus * spec.plant.second_moment
    print(
        "| wall | k (N/m^2) | Winkler length (mm) | body pen. (mm) | tip pen. (mm) | max force (N/m) | cold solve (s) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, (field, q) in walls.items():
        for k in (1e6, 3e6, 1e7):
            rod = ContactRod(spec, field, stiffness=k)
            t0 = time.perf_counter()
            sol = rod.solve(q)
            dt = time.perf_counter() - t0
            f = np.linalg.norm(sol.contact_force, axis=1).max()
            lam = 1e3 * (4 * EI / k) ** 0.25
            print(
                f"| {name} | {k:.0e} | {lam:.1f} | {1e3 * sol.penetration[:-1].max():.3f} | "
                f"{1e3 * sol.penetration[-1]:.3f} | {f:.0f} | {dt:.1f} |"
            )


if __name__ == "__main__":
    main()
