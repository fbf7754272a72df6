"""Evaluate the backbone of the paper's robot, compare the models, and save a figure.

.venv/bin/python examples/model_basics.py
"""

import numpy as np

import cwbc
from cwbc.model.plot import plot_backbones

spec = cwbc.RobotSpec.default()
q = np.array([0.01, 0.006, 0.0, 0.0, -0.004, 0.008, -0.01, 0.002, -0.006])
spec.check(q)

closed = cwbc.backbone(spec, q)
ode = cwbc.backbone(spec, q, method="ode", ds=1e-3)
print("tip (mm):", np.round(cwbc.tip(spec, q) * 1e3, 3))
print(f"closed form vs ODE at ds = 1 mm: {np.abs(closed - ode).max() * 1e9:.1f} nm")

Jc = cwbc.jacobian(spec, q)
Je = cwbc.jacobian(spec, q, method="exact")
print(f"central vs exact Jacobian: {np.linalg.norm(Jc - Je) / np.linalg.norm(Je):.2e} relative")

plot_backbones(spec, np.stack([spec.zero(), q]), "model_basics.png", labels=["straight", "q"])
print("wrote model_basics.png")
