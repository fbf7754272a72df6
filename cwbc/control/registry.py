"""Controllers by name: the one place where a name becomes a controller (``cwbc compare``,
``cwbc run-robot --controller``).

Names (:data:`CONTROLLER_NAMES`): ``mppi`` (whole-body MPPI), ``mpc`` (gradient MPC),
``mppi+mpc`` (MPPI seeded by the MPC plan), ``mpc<-mppi`` (the MPC started from the MPPI plan),
``pd`` (Jacobian PD, tip only), ``tip-mppi`` (MPPI with the tip terms only), ``policy`` (the
learned end-to-end policy of a ``cwbc train-policy`` folder).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from ..robot import RobotSpec
from .baselines import JacobianPD, PDConfig, TipMPPI
from .costs import CostWeights
from .gradient_mpc import GradientMPC, MPCConfig, MPCFromMPPI, MPPIFromMPC
from .gradient_mpc.nlp import SymbolicBackbone
from .interface import BackboneModel, Controller
from .mppi import MPPI, MPPIConfig
from .policy import load_policy

__all__ = ["CONTROLLER_NAMES", "make_controller", "config_class", "configured"]

CONTROLLER_NAMES = ("mppi", "mpc", "mppi+mpc", "mpc<-mppi", "pd", "tip-mppi", "policy")

_CONFIG_CLASS: dict[str, type] = {"mppi": MPPIConfig, "tip-mppi": MPPIConfig, "mpc": MPCConfig, "pd": PDConfig}


def config_class(name: str) -> type | None:
    """The configuration dataclass of the controller ``name`` (None for the pairs and the policy,
    which take their parts' configurations)."""
    _check(name)
    return _CONFIG_CLASS.get(name)


def _check(name: str) -> None:
    if name not in CONTROLLER_NAMES:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLER_NAMES)}, got {name!r}")


def make_controller(
    name: str,
    spec: RobotSpec,
    *,
    mppi: MPPIConfig | None = None,
    mpc: MPCConfig | None = None,
    pd: PDConfig | None = None,
    weights: CostWeights | None = None,
    policy_dir: str | os.PathLike[str] | None = None,
    model: BackboneModel | None = None,
    mpc_model: SymbolicBackbone | None = None,
) -> Controller:
    """A fresh controller of the kind ``name`` for ``spec``.

    mppi / mpc / pd : the configurations of the parts it uses (None: defaults); weights : the cost
    weights of the MPPI and MPC variants (``tip-mppi`` keeps only their tip terms); policy_dir :
    the trained policy's folder (required for ``policy``); model : the backbone model the MPPI
    parts plan with (e.g. a :class:`cwbc.learn.HybridModel`; None: the kinematic model);
    mpc_model : the same model as CasADi functions for the gradient-MPC parts (e.g.
    :func:`cwbc.learn.export.export_symbolic` of it; None: the closed form).  The Jacobian PD and
    the policy always use the kinematic model.
    """
    _check(name)
    mppi = MPPIConfig() if mppi is None else mppi
    mpc = MPCConfig() if mpc is None else mpc
    w = CostWeights() if weights is None else weights
    if name == "mppi":
        return MPPI(spec, mppi, w, model=model)
    if name == "mpc":
        return GradientMPC(spec, mpc, w, model=mpc_model)
    if name == "mppi+mpc":
        return MPPIFromMPC(MPPI(spec, mppi, w, model=model), GradientMPC(spec, mpc, w, model=mpc_model))
    if name == "mpc<-mppi":
        return MPCFromMPPI(MPPI(spec, mppi, w, model=model), GradientMPC(spec, mpc, w, model=mpc_model))
    if name == "pd":
        return JacobianPD(spec, PDConfig() if pd is None else pd)
    if name == "tip-mppi":
        return TipMPPI(spec, mppi, w, model=model)
    if policy_dir is None:
        raise ValueError("the policy controller needs policy_dir (a folder written by `cwbc train-policy`)")
    return load_policy(policy_dir, spec)


def configured(name: str, options: dict[str, Any], **fixed: Any) -> Any:
    """The configuration dataclass of ``name`` with ``options`` (field names checked: a wrong one
    is a ValueError listing the accepted fields) and ``fixed`` fields the caller sets (e.g. the
    control period) unless ``options`` gives them."""
    cls = config_class(name)
    if cls is None:
        if options:
            raise ValueError(f"controller {name!r} takes no options, got {sorted(options)}")
        return None
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(options) - fields
    if unknown:
        raise ValueError(f"unknown {name} option(s) {sorted(unknown)}; {cls.__name__} accepts {sorted(fields)}")
    return cls(**{**{k: v for k, v in fixed.items() if k in fields}, **options})
