"""Residual learning: backbone datasets, the ANODE hybrid model (torch + torchdiffeq), training,
and its CasADi export through l4casadi.

* :mod:`.dataset` -- sampling, plant evaluation and the ``.npz`` dataset format
* :mod:`.anode` -- the hybrid backbone ``f + f_theta`` integrated along the arc length
* :mod:`.hybrid` -- :class:`HybridModel`: numpy batch ``backbone`` / ``jacobian`` for controllers
* :mod:`.train` -- :func:`train_residual`, metrics, checkpoints, learning curve
* :mod:`.export` -- :func:`export_symbolic`: ``casadi.Function`` backbone and exact Jacobian
* :mod:`.fast` -- :class:`FastHybrid`: the same model without torch (compiled C kernel of
  :mod:`.kernel`, or numpy) with a forward-mode Jacobian; :func:`load_fast`
* :mod:`.grid` -- torchdiffeq's fixed-grid solvers over any array type (shared by the above)

Importing this package imports torch; :mod:`.export` also imports l4casadi.
"""

from .anode import HybridBackbone, HybridConfig
from .dataset import BackboneDataset, check_same_robot, load_dataset, make_dataset, sample_actuation, save_dataset
from .fast import FastHybrid, load_fast
from .hybrid import HybridModel, load_cached
from .train import TrainConfig, backbone_errors, evaluate_model, quick_config, train_residual

__all__ = [
    "BackboneDataset",
    "FastHybrid",
    "HybridBackbone",
    "HybridConfig",
    "HybridModel",
    "TrainConfig",
    "backbone_errors",
    "check_same_robot",
    "evaluate_model",
    "load_cached",
    "load_dataset",
    "load_fast",
    "make_dataset",
    "quick_config",
    "sample_actuation",
    "save_dataset",
    "train_residual",
]
