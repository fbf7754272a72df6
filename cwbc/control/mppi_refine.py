"""Proposal of MPPI's later sampling iterations (``MPPIConfig.iterations``).

The first iteration of :class:`cwbc.control.MPPI` samples around the shifted plan and around the
QP guide, the bounded minimum of the linearized objective without the obstacles.  When an
obstacle approaches, the guide's neighbourhood is barred and the weighted plan falls back to the
noisier shifted-plan group; a later iteration samples around that (clear) plan instead:

* ``n_blend`` blends ``plan + b_t (guide - plan)``, ``b_t`` linear in t between two uniform
  [0, 1] draws: how far toward the guide, early or late in the horizon, the plan can go and
  stay clear;
* on each blend, time-correlated noise projected into the null space of the tip Jacobian:
  posture changes that leave the tip where it is to first order, so the body can bend away from
  the obstacle while the tip stays on its reference (without it, constant small offsets);
* the rest: time-correlated noise around the plan, which is itself sample 0 (the iteration can
  keep it).
"""

from __future__ import annotations

import numpy as np

__all__ = ["draw_refinement"]


def draw_refinement(
    rng: np.random.Generator,
    out: np.ndarray,
    plan: np.ndarray,
    guide: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
    knots: np.ndarray,
    sigma: np.ndarray,
    null_sigma: np.ndarray,
    offset_sigma: np.ndarray,
    projector: np.ndarray,
    n_blend: int,
) -> int:
    """Fill ``out (K, T, nq)`` with the samples described in the module docstring and clamp
    them into ``[lo, hi]`` (each (T, nq)); return the index where the blends start.

    ``knots (T, n)`` interpolates n noise values per entry over the horizon (the controller's
    time correlation), ``sigma``, ``null_sigma`` and ``offset_sigma`` (nq,) are the standard
    deviations of the noise around the plan, of the null-space noise on the blends (all zero:
    constant offsets of ``offset_sigma`` instead) and ``projector (nq, nq)`` the tip null-space
    projector.  Without a guide every sample is noise around the plan.
    """
    K, T, nq = out.shape
    nb = min(n_blend, K - 1) if guide is not None else 0
    nr = int(K - nb)
    z = rng.standard_normal((nr, knots.shape[1], nq)) * sigma
    z[0] = 0.0
    np.matmul(knots, z, out=out[:nr])
    out[:nr] += plan
    if nb > 0 and guide is not None:
        ends = rng.uniform(0.0, 1.0, (nb, 2))
        b = ends[:, :1] + (ends[:, 1:] - ends[:, :1]) * np.linspace(0.0, 1.0, T)  # (nb, T)
        blend = out[nr:]
        np.multiply(b[:, :, None], guide - plan, out=blend)
        blend += plan
        if np.any(null_sigma > 0):
            zn = rng.standard_normal((nb, knots.shape[1], nq)) * null_sigma
            # projected at the knots, then interpolated (the same linear map, P applied to n knot
            # values instead of T steps, in one product; projector symmetric: rows of P v)
            zp = (zn.reshape(-1, nq) @ projector).reshape(zn.shape)
            blend += knots @ zp
        else:
            out[nr:] += rng.standard_normal((nb, 1, nq)) * offset_sigma
    np.maximum(out, lo, out=out)
    np.minimum(out, hi, out=out)
    return nr
