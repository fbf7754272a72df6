"""Residual learning: backbone datasets, the ANODE hybrid model (torch + torchdiffeq), training,
and its CasADi export through l4casadi.

* :mod:`.dataset` -- sampling, plant evaluation and the ``.npz`` dataset format
* :mod:`.anode` -- the hybrid backbone ``f + f_theta`` integrated along the arc length
* :mod:`.hybrid` -- :class:`HybridModel`: numpy batch ``backbone`` / ``jacobian`` for controllers
* :mod:`.train` -- :func:`train_residual`, metrics, checkpoints, learning curve
* :mod:`.export` -- :func:`export_symbolic`: ``casadi.Function`` backbone and exact Jacobian

Importing this package imports torch; :mod:`.export` also imports l4casadi.
"""

from .anode import HybridBackbone, HybridConfig
from .dataset import BackboneDataset, check_same_robot, load_dataset, make_dataset, sample_actuation, save_dataset
from .hybrid import HybridModel, load_cached
from .train import TrainConfig, backbone_errors, evaluate_model, quick_config, train_residual

__all__ = [
    "BackboneDataset",
    "HybridBackbone",
    "HybridConfig",
    "HybridModel",
    "TrainConfig",
    "backbone_errors",
    "check_same_robot",
    "evaluate_model",
    "load_cached",
    "load_dataset",
    "make_dataset",
    "quick_config",
    "sample_actuation",
    "save_dataset",
    "train_residual",
]
