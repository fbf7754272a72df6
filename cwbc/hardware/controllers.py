"""Controllers for the hardware loop, built by name.

A controller is a :class:`cwbc.control.Controller` (``step(q (nq,), tip_ref (T, 3), shape_ref=None,
obstacles=None) -> (nq,)``, ``reset(seed=None)``, ``info``); ``reset()`` is called before a run and
``config.horizon`` (or ``horizon``, if present) sets how many reference points T the loop passes.

Names: every controller of :data:`cwbc.control.CONTROLLER_NAMES` except ``policy`` (``mppi``,
``mpc``, ``mppi+mpc``, ``mpc<-mppi``, ``pd``, ``tip-mppi``; built by
:func:`cwbc.control.make_controller`, their control period set to the loop's), ``hold`` (returns
the measured actuation: nothing moves -- for link checks), and ``python:MODULE:FACTORY``
(``FACTORY(spec, dt)`` returns a controller; for your own code).
"""

from __future__ import annotations

import importlib
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..control import CONTROLLER_NAMES, ControlInfo, Controller, MPCConfig, MPPIConfig
from ..control import make_controller as make_named_controller
from ..control.registry import configured
from ..robot import RobotSpec

__all__ = ["CONTROLLERS", "make_controller", "HoldController", "controller_horizon"]

CONTROLLERS = (*(n for n in CONTROLLER_NAMES if n != "policy"), "hold", "python:MODULE:FACTORY")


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


def make_controller(name: str, spec: RobotSpec, dt: float, options: dict[str, Any] | None = None) -> Controller:
    """Build a controller by name (see the module docstring).  ``options`` override fields of
    the controller's config dataclass (``mppi``: e.g. ``{"n_samples": 1000, "horizon": 10}``;
    names are checked against the dataclass and a wrong one is a ``ValueError``)."""
    options = dict(options or {})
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
