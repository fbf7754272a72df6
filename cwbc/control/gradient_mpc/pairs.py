"""The two MPPI/MPC combinations: ``mpc<-mppi`` (:class:`MPCFromMPPI`) and ``mppi+mpc``
(:class:`MPPIFromMPC`), each a :class:`~cwbc.control.Controller`."""

from __future__ import annotations

import collections
import dataclasses
import time
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from ...geometry import ObstacleLike
from ..costs import CostWeights
from ..interface import ControlInfo
from ..mppi import MPPI, StepInfo
from ..validation import validate_instance
from .config import MPCStepInfo
from .controller import GradientMPC

__all__ = ["MPCFromMPPI", "MPPIFromMPC", "MPCFromMPPIInfo", "MPPIFromMPCInfo"]


@dataclass(frozen=True, kw_only=True)
class MPCFromMPPIInfo(MPCStepInfo):
    """Diagnostics of the last :meth:`MPCFromMPPI.step`: the MPC's (it chose the command), with
    ``t_step_s`` the whole step; ``mppi`` the MPPI step's :class:`~cwbc.control.StepInfo` and
    ``mppi_time_s`` its wall time, s."""

    mppi: StepInfo
    mppi_time_s: float


@dataclass(frozen=True, kw_only=True)
class MPPIFromMPCInfo(StepInfo):
    """Diagnostics of the last :meth:`MPPIFromMPC.step`: MPPI's (it chose the command), with
    ``t_step_s`` the whole step; ``mpc`` the MPC step's :class:`MPCStepInfo` and
    ``mpc_time_s`` its wall time, s."""

    mpc: MPCStepInfo
    mpc_time_s: float


_I = TypeVar("_I", bound=ControlInfo)


def _fields(info: ControlInfo) -> dict[str, Any]:
    """The fields of an info dataclass by name (values not copied)."""
    return {f.name: getattr(info, f.name) for f in dataclasses.fields(info)}


def _stepped(info: _I | None, name: str) -> _I:
    """The info a controller's step just set (``RuntimeError`` if the step set none)."""
    if info is None:
        raise RuntimeError(f"{name}.step returned without setting its info")
    return info


class _MPPIMPCPair:
    """Shared plumbing of the two MPPI/MPC combinations: both controllers get every reset,
    weight and bound change; solver statuses are the MPC's."""

    def __init__(self, mppi: MPPI, mpc: GradientMPC) -> None:
        _check_pair(mppi, mpc)
        self.mppi, self.mpc = mppi, mpc
        self.spec = mpc.spec
        self.info: ControlInfo | None = None

    @property
    def status_counts(self) -> collections.Counter[str]:
        return self.mpc.status_counts

    def reset(self, seed: int | None = None) -> None:
        self.mppi.reset(seed)
        self.mpc.reset(seed)
        self.info = None

    def set_weights(self, weights: CostWeights | None = None, **changes: Any) -> CostWeights:
        self.mppi.set_weights(weights, **changes)
        return self.mpc.set_weights(weights, **changes)

    def set_bounds(self, q_min: ArrayLike | None = None, q_max: ArrayLike | None = None) -> None:
        self.mppi.set_bounds(q_min, q_max)
        self.mpc.set_bounds(q_min, q_max)


class MPCFromMPPI(_MPPIMPCPair):
    """``mpc<-mppi``: MPPI runs first; the gradient MPC starts from the MPPI plan (primal; its
    own shifted duals) and returns the command.  ``mppi`` and ``mpc`` are built controllers
    with the same horizon.  ``info`` (:class:`MPCFromMPPIInfo`) is the MPC's with the MPPI part
    beside it; ``mppi_time_s`` the MPPI part of the last step."""

    info: MPCFromMPPIInfo | None

    def __init__(self, mppi: MPPI, mpc: GradientMPC) -> None:
        super().__init__(mppi, mpc)
        self.config = mpc.config
        self.mppi_time_s = 0.0

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        self.mppi.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.mppi_time_s = time.perf_counter() - t0
        cmd = self.mpc.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles, guess=self.mppi.plan)
        self.info = MPCFromMPPIInfo(
            **{**_fields(_stepped(self.mpc.info, "mpc")), "t_step_s": time.perf_counter() - t0},
            mppi=_stepped(self.mppi.info, "mppi"),
            mppi_time_s=self.mppi_time_s,
        )
        return cmd


class MPPIFromMPC(_MPPIMPCPair):
    """``mppi+mpc``: the gradient MPC runs first (warm-started from its own shifted solution);
    its plan becomes the nominal sequence MPPI samples around (:meth:`MPPI.warm_start`), and
    MPPI's importance-weighted plan is the command -- the sampler keeps the MPPI barrier and can
    still leave a poor local optimum.  ``info`` (:class:`MPPIFromMPCInfo`) is MPPI's with the MPC
    part beside it; ``mpc_time_s`` the MPC part of the last step."""

    info: MPPIFromMPCInfo | None

    def __init__(self, mppi: MPPI, mpc: GradientMPC) -> None:
        super().__init__(mppi, mpc)
        self.config = mppi.config
        self.mpc_time_s = 0.0

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        self.mpc.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.mpc_time_s = time.perf_counter() - t0
        plan = self.mpc.plan  # (T, nq) for this step
        if plan is None:
            raise RuntimeError("mpc.step returned without a plan")
        self.mppi.warm_start(plan)
        cmd = self.mppi.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.info = MPPIFromMPCInfo(
            **{**_fields(_stepped(self.mppi.info, "mppi")), "t_step_s": time.perf_counter() - t0},
            mpc=_stepped(self.mpc.info, "mpc"),
            mpc_time_s=self.mpc_time_s,
        )
        return cmd


def _check_pair(mppi: MPPI, mpc: GradientMPC) -> None:
    validate_instance(mpc, GradientMPC, "mpc")
    if not isinstance(mppi, MPPI):
        raise ValueError(f"mppi must be an MPPI controller, got {type(mppi).__name__}")
    if int(mppi.config.horizon) != mpc.config.horizon:
        raise ValueError(f"MPPI horizon {mppi.config.horizon} and MPC horizon {mpc.config.horizon} must be equal")
    if int(mppi.config.points_per_segment) != mpc.config.points_per_segment:
        raise ValueError("MPPI and MPC must use the same points_per_segment (the shape reference is shared)")
    if abs(float(mppi.config.dt) - mpc.config.dt) > 1e-12:
        raise ValueError(f"MPPI dt {mppi.config.dt} and MPC dt {mpc.config.dt} must be equal")
