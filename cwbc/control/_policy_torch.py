"""A small differentiable torch version of the closed-form constant-curvature backbone
(:func:`cwbc.model.kinematics.closed_form`), for training the learned policy baseline.

``torch_backbone(spec, q (..., nq), points_per_segment) -> (..., m, 3)``, any dtype/device
of ``q``; the same equations as :mod:`cwbc.model.symbolic` (``sin(theta)/theta`` and
``(1 - cos theta)/theta^2`` as functions of ``theta^2`` with a Taylor series below
``theta^2 = 0.25``, so values and gradients are finite at the straight robot).  Agrees with
:func:`cwbc.backbone` to round-off in float64 (tested to 1e-9 m).

(``cwbc.learn`` has an ODE-integrated hybrid torch model; the policy only needs the nominal
closed form, which is exact and much cheaper to differentiate in a training loop.)
"""

from __future__ import annotations

import torch

from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec

__all__ = ["torch_backbone"]

_SERIES = 0.25


def _a_b(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``A = sin t / t`` and ``B = (1 - cos t) / t^2`` of ``x = t^2``."""
    a_ser = 1 - x / 6 * (1 - x / 20 * (1 - x / 42 * (1 - x / 72 * (1 - x / 110 * (1 - x / 156)))))
    b_ser = 0.5 * (1 - x / 12 * (1 - x / 30 * (1 - x / 56 * (1 - x / 90 * (1 - x / 132 * (1 - x / 182))))))
    small = x < _SERIES
    xs = torch.where(small, torch.ones_like(x), x)
    t = torch.sqrt(xs)
    a = torch.where(small, a_ser, torch.sin(t) / t)
    b = torch.where(small, b_ser, (1 - torch.cos(t)) / xs)
    return a, b


def torch_backbone(spec: RobotSpec, q: torch.Tensor, points_per_segment: int = 10) -> torch.Tensor:
    """Backbone points (..., m, 3) of actuations ``q (..., nq)`` (torch, differentiable)."""
    pps = check_points_per_segment(points_per_segment)
    if q.shape[-1] != spec.nq:
        raise ValueError(f"q must have {spec.nq} entries in its last dimension, got shape {tuple(q.shape)}")
    batch = q.shape[:-1]
    frac = torch.arange(1, pps + 1, dtype=q.dtype, device=q.device) / pps  # (pps,)
    p_base = torch.zeros(batch + (3,), dtype=q.dtype, device=q.device)
    R_base = torch.eye(3, dtype=q.dtype, device=q.device).expand(batch + (3, 3))
    out = []
    for i, seg in enumerate(spec.segments):
        dl, c1, c2 = q[..., 3 * i], q[..., 3 * i + 1], q[..., 3 * i + 2]
        l = seg.l0 + dl
        ux = -c2 / (l * seg.d)
        uy = c1 / (l * seg.d)
        k2 = ux * ux + uy * uy
        s = l[..., None] * frac  # (..., pps)
        a, b = _a_b(k2[..., None] * s * s)
        sa, s2b = s * a, s * s * b
        p_loc = torch.stack([s2b * uy[..., None], -s2b * ux[..., None], sa], dim=-1)  # (..., pps, 3)
        pts = p_base[..., None, :] + torch.einsum("...ij,...nj->...ni", R_base, p_loc)
        out.append(pts)
        # end frame of the segment
        sa_e, s2b_e = sa[..., -1], s2b[..., -1]
        R_end = torch.stack(
            [
                torch.stack([1 - s2b_e * uy * uy, s2b_e * ux * uy, sa_e * uy], dim=-1),
                torch.stack([s2b_e * ux * uy, 1 - s2b_e * ux * ux, -sa_e * ux], dim=-1),
                torch.stack([-sa_e * uy, sa_e * ux, 1 - s2b_e * k2], dim=-1),
            ],
            dim=-2,
        )
        p_base = pts[..., -1, :]
        R_base = R_base @ R_end
    return torch.cat(out, dim=-2)
