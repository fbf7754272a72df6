"""Learn the mismatch between the kinematic model and the Cosserat "real robot" (small run).

    python examples/learn_residual.py [OUT_DIR]

Samples 600 Cosserat equilibria, trains the ANODE residual for 400 iterations (a few minutes on
two cores), prints nominal vs hybrid errors on held-out samples, and checks the CasADi export.
The full run is `cwbc train-residual` (see docs/howto/learned-residual.md).
"""

import sys
from dataclasses import replace

import numpy as np

from cwbc import RobotSpec
from cwbc.learn import HybridModel, TrainConfig, evaluate_model, make_dataset, train_residual
from cwbc.learn.export import check_export, export_symbolic

out = sys.argv[1] if len(sys.argv) > 1 else "results/example_residual"
spec = RobotSpec.default()
train = make_dataset(spec, 600, seed=1, plant="cosserat")
test = make_dataset(spec, 200, seed=2, plant="cosserat")
cfg = TrainConfig(iterations=400, batch_size=128, eval_every=50, seed=0)
cfg = replace(cfg, model=replace(cfg.model, hidden=(128, 128)))
train_residual(train, out, cfg, threads=2)

model = HybridModel.load(out)  # what a controller would use: model.backbone(q, pps), model.jacobian(q, pps)
res = evaluate_model(model, test)
print(
    f"held-out mean backbone error: nominal {res['nominal']['mean_m'] * 1e3:.2f} mm, "
    f"hybrid {res['hybrid']['mean_m'] * 1e3:.2f} mm"
)
J = model.jacobian(np.zeros(spec.nq))
print("Jacobian at q = 0:", J.shape)
sym = export_symbolic(model)  # casadi.Functions: sym.backbone (q -> x (3m,)), sym.jacobian (q -> J)
print("CasADi vs torch:", check_export(model, sym, n=2))
