"""The model demo behind ``cwbc demo``: named shapes, closed form vs ODE, Jacobians, a figure."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_json_atomic
from ..robot import RobotSpec
from .jacobian import central_jacobian, exact_jacobian
from .kinematics import backbone
from .plot import plot_backbones

__all__ = ["demo_configurations", "run_model_demo"]


def demo_configurations(spec: RobotSpec, seed: int = 0) -> dict[str, np.ndarray]:
    """A few characteristic actuation vectors inside the limits: straight, planar bend, S-curve,
    out-of-plane twist, extended and retracted, and one random configuration."""
    n = spec.n_segments
    c = np.array([s.c_limits[1] for s in spec.segments])
    lo = np.array([s.dl_limits[0] for s in spec.segments])
    hi = np.array([s.dl_limits[1] for s in spec.segments])
    confs = {"straight": np.zeros(spec.nq)}
    q = np.zeros((n, 3))
    q[:, 1] = 0.5 * c
    confs["planar bend"] = q.ravel()
    q = np.zeros((n, 3))
    q[:, 1] = 0.6 * c * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    confs["S-curve"] = q.ravel()
    q = np.zeros((n, 3))
    ang = np.arange(n) * 2.0 * np.pi / 3.0
    q[:, 1], q[:, 2] = 0.5 * c * np.cos(ang), 0.5 * c * np.sin(ang)
    confs["3D twist"] = q.ravel()
    q = np.zeros((n, 3))
    q[:, 0] = 0.8 * hi
    q[:, 2] = 0.3 * c
    confs["extended, bent in y"] = q.ravel()
    q = np.zeros((n, 3))
    q[:, 0] = 0.8 * lo
    q[:, 1] = -0.4 * c
    confs["retracted, bent in -x"] = q.ravel()
    confs["random"] = np.random.default_rng(seed).uniform(spec.q_min, spec.q_max)
    for name, v in confs.items():
        spec.check(v, name)
    return confs


def run_model_demo(spec: RobotSpec, out: Path, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Evaluate the demo configurations with both models, compare Jacobians, write
    ``out/shapes.png``, ``out/model_demo.json`` and ``out/robot.toml``; return the summary."""
    out = Path(out)
    confs = demo_configurations(spec)
    names = list(confs)
    qs = np.stack([confs[k] for k in names])
    cf = backbone(spec, qs, 10)
    ode = backbone(spec, qs, 10, method="ode", ds=1e-3)
    jc = central_jacobian(spec, qs, 10)
    je = exact_jacobian(spec, qs, 10)
    rows = []
    echo(f"cwbc model demo: {spec.name}, {spec.n_segments} segments, nq = {spec.nq}, 30 backbone points")
    echo(
        f"{'configuration':24s} {'tip x (mm)':>10s} {'tip y (mm)':>10s} {'tip z (mm)':>10s} "
        f"{'|ODE-CF| (um)':>14s} {'J rel.err':>10s}"
    )
    for i, name in enumerate(names):
        tip = cf[i, -1]
        d_ode = float(np.abs(ode[i] - cf[i]).max())
        jrel = float(np.linalg.norm(jc[i] - je[i]) / np.linalg.norm(je[i]))
        rows.append(
            {
                "name": name,
                "q": qs[i].tolist(),
                "tip_m": tip.tolist(),
                "ode_vs_closed_form_max_m": d_ode,
                "jacobian_central_vs_exact_rel": jrel,
            }
        )
        echo(
            f"{name:24s} {tip[0] * 1e3:10.2f} {tip[1] * 1e3:10.2f} {tip[2] * 1e3:10.2f} "
            f"{d_ode * 1e6:14.4f} {jrel:10.2e}"
        )
    png = out / "shapes.png"
    plot_backbones(spec, qs, png, labels=names, title=f"cwbc demo: {spec.name} backbones (closed form)")
    summary = {"robot": spec.to_dict(), "points_per_segment": 10, "ode_ds_m": 1e-3, "configurations": rows}
    write_json_atomic(out / "model_demo.json", summary)
    spec.to_toml(out / "robot.toml")
    echo(f"wrote {png}, {out / 'model_demo.json'}, {out / 'robot.toml'}")
    return summary
