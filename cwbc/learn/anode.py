"""The hybrid backbone model: the kinematic arc-length ODE ``f`` plus a learned residual
``f_theta`` (an Augmented Neural ODE after Kasaei et al. 2025), integrated with torchdiffeq.

State and inputs
----------------
Along the arc length the state is the augmented vector (``D = 12 + nq``; 21 for the paper's
robot)::

    z = [p (3), R (9, row-major), a (nq)]

``p, R`` are the backbone frame; ``a`` are the ANODE *augmented channels*, initialised at the
base to the actuation scaled to [-1, 1] (``a0 = (q - mid) / half_range``).  The nominal
dynamics are the kinematic model of :mod:`cwbc.model.kinematics`::

    p' = R e3,   R' = R [u_i]x,   a' = 0       (u_i: curvature of the current segment)

and the hybrid model integrates ``z' = f(z; q) + f_theta(z, s)``.  ``f_theta`` is an MLP
``(D [+1]) -> 256 -> 256 -> D`` (LeakyReLU hidden, Tanh output times a fixed per-channel
scale).  Its inputs are the state ``z`` (which carries the actuation through ``a``) and, with
``time_input=True`` (default), the arc length from the base ``s / L_ref`` (``L_ref`` = the
longest possible robot): the paper's ``f_theta(p, u, t)`` is "time"-dependent, and the load of
a rod under its own weight depends on where along it one is.  With ``time_input=False`` the
network is exactly the paper's 21-256-256-21.  The residual may change ``a`` along the rod (the
"augmented" dimensions of an ANODE); the nominal part always uses the true actuation, so with
``f_theta = 0`` the model *is* the kinematic model.

Segments and different lengths in one batch
-------------------------------------------
Segments are integrated one after the other (one solver call each; the end state of one is the
initial state of the next).  Within a segment each sample ``b`` of length ``l_b`` is
integrated over a shared solver variable ``tau`` in unit steps: sample ``b`` advances
``h_b = l_b / (pps k_b)`` metres of arc length per unit of ``tau`` (``k_b`` steps between two
backbone points, so ``h_b <= ds``) and its backbone point ``j`` is the state at
``tau = j k_b``.  The batch is integrated to the largest ``tau`` it needs
(``pps max_b k_b``); beyond its own end ``tau = pps k_b`` a sample's derivative is masked to
zero and its read-out is its last valid state (the paper's "integrate all to the largest
length, propagate the last valid state").  ``length_batching`` chooses ``k_b``:

* ``"normalized"`` (default): the same ``k = ceil(l_max / (pps ds))`` for every sample, from
  the robot's longest possible segment.  The model is then a smooth function of ``q``,
  independent of what else is in the batch, and identical in the CasADi export.
* ``"masked"``: ``k_b = ceil(l_b / (pps ds))`` per sample (steps as close to ``ds`` as
  possible, as a fixed-step ODE over a uniform arc-length grid would take); shorter samples
  finish early and are held.  The step count jumps with ``q``, so this mode is not exported.

Solvers (torchdiffeq fixed grid, unit steps in ``tau``): ``fixed_adams`` / ``implicit_adams``
(default, as in the paper) run as Adams-Bashforth-Moulton PECE (``max_order=4``: AB3
predictor, AM4 corrector applied once -- the convergence tolerance is set so the corrector is
never iterated, which makes the scheme deterministic and reproducible in CasADi; the first two
steps of every segment are RK4, as in torchdiffeq), ``explicit_adams``, ``rk4`` (torchdiffeq's
3/8 rule), ``midpoint``, ``euler``.

Shapes: ``q (B, nq)`` tensors; points ``(B, m, 3)``, ``m = n_segments * pps``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn
from torchdiffeq import odeint

from .._checks import bounded, check_keys, choice, flag, validate_fields
from ..robot import RobotSpec

__all__ = [
    "HybridConfig",
    "ResidualMLP",
    "HybridBackbone",
    "SOLVERS",
    "LENGTH_BATCHING",
    "solver_options",
]

SOLVERS = ("fixed_adams", "implicit_adams", "explicit_adams", "rk4", "midpoint", "euler")
LENGTH_BATCHING = ("normalized", "masked")
_ADAMS = ("fixed_adams", "implicit_adams", "explicit_adams")


@dataclass(frozen=True)
class HybridConfig:
    """Architecture and integration of the hybrid model (saved with every trained model).

    Parameters
    ----------
    hidden : tuple of int
        Hidden layer widths of ``f_theta`` (paper: (256, 256)).
    time_input : bool
        Feed the normalized arc length ``s / L_ref`` to ``f_theta`` as an extra input.
    solver : str
        One of :data:`SOLVERS` (paper: fixed Adams).
    ds : float
        Largest arc-length step in metres (> 0).  Default 0.008 m: one step between two of
        the 10 points of the paper robot's longest segment.
    length_batching : "normalized" | "masked"
        How samples of different lengths share the solver grid (module docstring).
    max_order : int
        Adams order cap passed to torchdiffeq (>= 4; 4 = AB3/AM4).
    negative_slope : float
        LeakyReLU slope.
    out_scale_p, out_scale_R, out_scale_a : float
        Tanh output scale of the residual on ``p'`` (dimensionless), ``R'`` (1/m) and ``a'``
        (1/m): the largest correction ``f_theta`` can make.
    """

    hidden: tuple[int, ...] = (256, 256)
    time_input: bool = flag(True)
    solver: str = choice("fixed_adams", SOLVERS)
    ds: float = bounded(0.008, gt=0, unit="m")
    length_batching: str = choice("normalized", LENGTH_BATCHING)
    max_order: int = bounded(4, ge=4, le=12, integer=True)
    negative_slope: float = bounded(0.01, ge=0)
    out_scale_p: float = bounded(0.2, gt=0)
    out_scale_R: float = bounded(20.0, gt=0)
    out_scale_a: float = bounded(10.0, gt=0)

    def __post_init__(self) -> None:
        validate_fields(self)
        hidden = tuple(self.hidden) if isinstance(self.hidden, (list, tuple)) else None
        if not hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden):
            raise ValueError(f"hidden must be a non-empty list of positive layer widths, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> HybridConfig:
        check_keys(data, {f.name for f in fields(cls)}, "model config")
        return cls(**dict(data))


def solver_options(cfg: HybridConfig, perturb: bool) -> dict[str, Any]:
    """Keyword arguments of ``torchdiffeq.odeint`` for the unit-step grid in ``tau``."""
    opts: dict[str, Any] = {"step_size": 1.0, "perturb": perturb}
    kw: dict[str, Any] = {"method": cfg.solver, "options": opts}
    if cfg.solver in _ADAMS:
        opts["max_order"] = cfg.max_order
    if cfg.solver in ("fixed_adams", "implicit_adams"):
        # the corrector is applied exactly once (PECE): a tolerance no correction can fail
        kw["rtol"] = 1e30
        kw["atol"] = 1e30
    return kw


class ResidualMLP(nn.Module):
    """``f_theta``: raw inputs ``x (B, n_in)`` = ``[p, R, a (, s)]`` -> residual ``(B, D)``.

    Inputs are normalized inside (``p / L_ref``, ``s / L_ref``; ``R`` and ``a`` are O(1)), the
    output is ``tanh(.) * out_scale`` per channel.  2-D batch-first in and out, as l4casadi
    expects.  The last layer starts at zero, so an untrained model is the kinematic model.
    """

    in_scale: torch.Tensor  # buffers (registered in __init__)
    out_scale: torch.Tensor

    def __init__(
        self,
        n_state: int,
        n_in: int,
        hidden: tuple[int, ...],
        negative_slope: float,
        in_scale: torch.Tensor,
        out_scale: torch.Tensor,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = n_in
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LeakyReLU(negative_slope)]
            width = h
        last = nn.Linear(width, n_state)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        layers += [last, nn.Tanh()]
        self.net = nn.Sequential(*layers)
        self.register_buffer("in_scale", in_scale.reshape(1, n_in).clone(), persistent=False)
        self.register_buffer("out_scale", out_scale.reshape(1, n_state).clone(), persistent=False)
        self.n_in = n_in
        self.n_state = n_state

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x * self.in_scale) * self.out_scale
        return out


def _hat(u: torch.Tensor) -> torch.Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrices."""
    z = torch.zeros_like(u[:, 0])
    return torch.stack(
        [
            torch.stack([z, -u[:, 2], u[:, 1]], -1),
            torch.stack([u[:, 2], z, -u[:, 0]], -1),
            torch.stack([-u[:, 1], u[:, 0], z], -1),
        ],
        -2,
    )


class _SegmentODE(nn.Module):
    """Right-hand side ``dz/dtau`` of one segment for a batch."""

    def __init__(
        self,
        U: torch.Tensor,
        h: torch.Tensor,
        tau_end: torch.Tensor,
        s0: torch.Tensor,
        residual: ResidualMLP | None,
        time_input: bool,
        nq: int,
    ) -> None:
        super().__init__()
        self.U, self.h, self.tau_end, self.s0 = U, h, tau_end, s0
        self.residual, self.time_input, self.nq = residual, time_input, nq

    def forward(self, tau: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        B = z.shape[0]
        R = z[:, 3:12].reshape(B, 3, 3)
        dz = torch.cat([R[:, :, 2], (R @ self.U).reshape(B, 9), z.new_zeros(B, self.nq)], dim=1)
        if self.residual is not None:
            if self.time_input:
                s = self.s0 + self.h * torch.minimum(tau, self.tau_end)
                dz = dz + self.residual(torch.cat([z, s[:, None]], dim=1))
            else:
                dz = dz + self.residual(z)
        speed = self.h * (tau < self.tau_end).to(z.dtype)
        return dz * speed[:, None]


class HybridBackbone(nn.Module):
    """The hybrid backbone as a torch module: ``forward(q (B, nq), pps) -> points (B, m, 3)``.

    ``residual=False`` builds the nominal model (``f_theta = 0``) with the same integrator.
    Works in the dtype of its parameters/buffers (``.double()`` for float64).
    """

    q_mid: torch.Tensor  # buffers (registered in __init__): the robot's constants
    q_half: torch.Tensor
    l0: torch.Tensor
    d: torch.Tensor

    def __init__(self, spec: RobotSpec, config: HybridConfig | None = None, residual: bool = True) -> None:
        super().__init__()
        self.spec = spec
        self.config = config or HybridConfig()
        nq = spec.nq
        self.n_state = 12 + nq
        self.n_in = self.n_state + (1 if self.config.time_input else 0)
        self.l_ref = float(sum(s.l_max for s in spec.segments))
        q_min = torch.tensor(np.array(spec.q_min), dtype=torch.float64)
        q_max = torch.tensor(np.array(spec.q_max), dtype=torch.float64)
        # robot constants: not in the state dict, so a model trained in float32 evaluates with
        # the exact float64 geometry after ``.double()``
        self.register_buffer("q_mid", 0.5 * (q_min + q_max), persistent=False)
        self.register_buffer("q_half", 0.5 * (q_max - q_min), persistent=False)
        self.register_buffer("l0", torch.tensor(spec.l0, dtype=torch.float64), persistent=False)
        self.register_buffer("d", torch.tensor(spec.d, dtype=torch.float64), persistent=False)
        self.l_max = [s.l_max for s in spec.segments]
        if residual:
            c = self.config
            in_scale = torch.ones(self.n_in, dtype=torch.float64)
            in_scale[:3] = 1.0 / self.l_ref
            if c.time_input:
                in_scale[-1] = 1.0 / self.l_ref
            out_scale = torch.cat(
                [torch.full((3,), c.out_scale_p), torch.full((9,), c.out_scale_R), torch.full((nq,), c.out_scale_a)]
            ).to(torch.float64)
            self.residual: ResidualMLP | None = ResidualMLP(
                self.n_state, self.n_in, c.hidden, c.negative_slope, in_scale, out_scale
            )
        else:
            self.residual = None

    # ------------------------------------------------------------------ helpers
    def initial_state(self, q: torch.Tensor) -> torch.Tensor:
        """z0 (B, D) at the base: p = 0, R = I, a = scaled actuation."""
        B = q.shape[0]
        eye = torch.eye(3, dtype=q.dtype, device=q.device).reshape(1, 9).expand(B, 9)
        return torch.cat([q.new_zeros(B, 3), eye, (q - self.q_mid) / self.q_half], dim=1)

    def fixed_steps_per_point(self, segment: int, pps: int) -> int:
        """``k`` of ``length_batching="normalized"``: set by the segment's longest possible length."""
        return max(1, math.ceil(self.l_max[segment] / (pps * self.config.ds) - 1e-9))

    def steps_per_point(self, lengths: torch.Tensor, segment: int, pps: int) -> tuple[torch.Tensor, int]:
        """``k_b`` (B,) integer steps between consecutive points of segment ``segment``, and their max."""
        if self.config.length_batching == "normalized":
            k = self.fixed_steps_per_point(segment, pps)
            return torch.full(lengths.shape, k, dtype=torch.long, device=lengths.device), k
        kb = torch.clamp(torch.ceil(lengths.detach() / (pps * self.config.ds) - 1e-9).to(torch.long), min=1)
        return kb, int(kb.max().item()) if kb.numel() else 1

    # ------------------------------------------------------------------ forward
    def forward(
        self, q: torch.Tensor, points_per_segment: int = 10, frames: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """q (B, nq) -> points (B, m, 3) (and the full states (B, m, D) when ``frames``)."""
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must be a tensor of shape (B, {self.spec.nq}), got {tuple(q.shape)}")
        pps = int(points_per_segment)
        B = q.shape[0]
        c = self.config
        l = self.l0 + q[:, 0::3]  # (B, nseg)
        ld = l * self.d
        u = torch.stack([-q[:, 2::3] / ld, q[:, 1::3] / ld, torch.zeros_like(ld)], dim=-1)  # (B, nseg, 3)
        z = self.initial_state(q)
        s0 = q.new_zeros(B)
        opts = solver_options(c, perturb=True)  # exact switch-off at each sample's own end
        out = []
        arange_b = torch.arange(B, device=q.device)
        j = torch.arange(1, pps + 1, device=q.device)
        for i in range(self.spec.n_segments):
            k, k_max = self.steps_per_point(l[:, i], i, pps)  # (B,), int
            h = l[:, i] / (pps * k).to(q.dtype)
            tau_end = (pps * k).to(q.dtype)
            n_max = pps * k_max
            func = _SegmentODE(_hat(u[:, i]), h, tau_end, s0, self.residual, c.time_input, self.spec.nq)
            t = torch.arange(n_max + 1, dtype=q.dtype, device=q.device)
            sol = odeint(func, z, t, **opts)  # (n_max + 1, B, D)
            idx = j[None, :] * k[:, None]  # (B, pps)
            pts = sol[idx, arange_b[:, None]]  # (B, pps, D)
            out.append(pts)
            z = pts[:, -1]
            s0 = s0 + l[:, i]
        states = torch.cat(out, dim=1)  # (B, m, D)
        points = states[:, :, :3]
        return (points, states) if frames else points
