"""Controllers for the hardware loop, built by name.

A controller is a :class:`cwbc.control.Controller` (``step(q (nq,), tip_ref (T, 3), shape_ref=None,
obstacles=None) -> (nq,)``, ``reset(seed=None)``, ``info``); ``reset()`` is called before a run and
``config.horizon`` (or ``horizon``, if present) sets how many reference points T the loop passes.

Names: every controller of :data:`cwbc.control.CONTROLLER_NAMES` except ``policy`` (``mppi``,
``mpc``, ``mppi+mpc``, ``mpc<-mppi``, ``pd``, ``tip-mppi``; built by
:func:`cwbc.control.make_controller`, their control period set to the loop's), ``hold`` (returns
the measured actuation: nothing moves -- for link checks), and ``python:MODULE:FACTORY``
(``FACTORY(spec, dt)`` returns a controller; for your own code).

``model`` (a learned :class:`cwbc.learn.HybridModel`, :func:`load_model`) makes ``mppi`` plan
with it; ``shape_feedback`` wraps ``mppi`` in :class:`cwbc.control.ShapeFeedback`: it plans with
the model (kinematic or learned) corrected by the measured offset of every backbone point
(:class:`cwbc.control.ShapeCorrectedModel`, the same code ``cwbc simulate --shape-feedback`` runs).
"""

from __future__ import annotations

import importlib
import os
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..control import (
    CONTROLLER_NAMES,
    MPPI,
    ControlInfo,
    Controller,
    MPCConfig,
    MPPIConfig,
    ShapeCorrectedModel,
    ShapeFeedback,
)
from ..control import make_controller as make_named_controller
from ..control.feedback import DEFAULT_FEEDBACK_GAIN
from ..control.registry import configured
from ..robot import RobotSpec

__all__ = ["CONTROLLERS", "MODEL_CONTROLLERS", "make_controller", "load_model", "HoldController", "controller_horizon"]

CONTROLLERS = (*(n for n in CONTROLLER_NAMES if n != "policy"), "hold", "python:MODULE:FACTORY")
#: Controllers that can plan with a learned model and with whole-shape feedback.
MODEL_CONTROLLERS = ("mppi",)
#: Weight of a new SHAPE measurement in the offset estimate (as ``cwbc simulate --shape-feedback``).
FEEDBACK_GAIN = DEFAULT_FEEDBACK_GAIN


def load_model(path: str | os.PathLike[str], spec: RobotSpec) -> Any:
    """The learned hybrid model of a ``cwbc train-residual --out DIR`` folder (or its
    ``model.pt``), checked to describe ``spec``'s robot: ValueError when its segments (rest length,
    tendon distance) differ, as :class:`cwbc.control.ShapeCorrectedModel` checks them.  Returned
    behind :class:`cwbc.learn.FastHybrid` (the same maths as the torch model, backbone and exact
    Jacobian in one pass: fast enough to plan with at rate).  (Imports torch.)"""
    from ..learn import load_fast

    model = load_fast(path)
    try:
        ShapeCorrectedModel(spec, model)  # the one geometry check
    except ValueError as exc:
        raise ValueError(f"--model {path}: {exc}; train a model on this robot's data") from None
    return model


class HoldController:
    """Returns the measured actuation unchanged (the robot holds still).

    A :class:`cwbc.control.Controller`: ``info`` is None before the first step and after
    :meth:`reset`, then a :class:`cwbc.control.ControlInfo` with the step's time
    (no objective: ``cost`` NaN)."""

    horizon = 1

    def __init__(self) -> None:
        self.info: ControlInfo | None = None

    def reset(self, seed: int | None = None) -> None:
        """Forget the last step's info; ``seed`` is accepted and unused (nothing is random)."""
        self.info = None

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: object = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        out = np.array(q, dtype=float)
        self.info = ControlInfo(t_step_s=time.perf_counter() - t0)
        return out


def controller_horizon(ctrl: object, default: int = 10) -> int:
    """How many reference points the controller wants: ``config.horizon``, ``horizon``, or ``default``."""
    for obj in (getattr(ctrl, "config", None), ctrl):
        h = getattr(obj, "horizon", None)
        if isinstance(h, (int, np.integer)) and h >= 1:
            return int(h)
    return default


def make_controller(
    name: str,
    spec: RobotSpec,
    dt: float,
    options: dict[str, Any] | None = None,
    model: Any = None,
    shape_feedback: bool = False,
    feedback_gain: float = FEEDBACK_GAIN,
) -> Controller:
    """Build a controller by name (see the module docstring).  ``options`` override fields of
    the controller's config dataclass (``mppi``: e.g. ``{"samples": 1000, "horizon": 10}``;
    names are checked against the dataclass and a wrong one is a ``ValueError``).  ``model``: a
    learned model to plan with; ``shape_feedback``: plan with the shape-corrected model
    (``feedback_gain``: weight in (0, 1] of a new measurement); both only for
    :data:`MODEL_CONTROLLERS`."""
    options = dict(options or {})
    if (model is not None or shape_feedback) and name not in MODEL_CONTROLLERS:
        what = "a learned model (--model)" if model is not None else "whole-shape feedback (--shape-feedback)"
        raise ValueError(
            f"controller {name!r} cannot plan with {what}: use one of {MODEL_CONTROLLERS}"
            + ("" if model is not None else ", or the tip-only correction (--tip-feedback) with this controller")
        )
    if name in MODEL_CONTROLLERS:
        cfg = configured(name, options, dt=float(dt))
        if shape_feedback:
            corrected = ShapeCorrectedModel(spec, model, gain=feedback_gain)
            return ShapeFeedback(MPPI(spec, cfg, model=corrected), corrected, cfg.points_per_segment)
        return MPPI(spec, cfg, model=model)
    if name == "hold":
        if options:
            raise ValueError(f"controller 'hold' takes no options, got {sorted(options)}")
        return HoldController()
    if name in CONTROLLERS[:-2]:
        cfgs: dict[str, Any] = {"mppi": MPPIConfig(dt=float(dt)), "mpc": MPCConfig(dt=float(dt))}
        cfg = configured(name, options, dt=float(dt))  # the controller's own config, options checked
        if cfg is not None:
            cfgs[{"mppi": "mppi", "tip-mppi": "mppi", "mpc": "mpc", "pd": "pd"}[name]] = cfg
        return make_named_controller(name, spec, **cfgs)
    if name.startswith("python:"):
        parts = name.split(":")
        if len(parts) != 3 or not parts[1] or not parts[2]:
            raise ValueError(f"controller must look like python:MODULE:FACTORY, got {name!r}")
        try:
            mod = importlib.import_module(parts[1])
        except ImportError as exc:
            raise ValueError(f"cannot import module {parts[1]!r} for the controller: {exc}") from None
        factory = getattr(mod, parts[2], None)
        if factory is None or not callable(factory):
            raise ValueError(f"module {parts[1]!r} has no callable {parts[2]!r}")
        ctrl: Controller = factory(spec, dt, **options)
        if not callable(getattr(ctrl, "step", None)):
            raise ValueError(f"{name} returned {type(ctrl).__name__}, which has no step() method")
        return ctrl
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {name!r}")
