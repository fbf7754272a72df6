"""Backbone Jacobians ``dx/dq``: batch central differences and exact (CasADi).

``x`` is the backbone flattened point by point (x, y, z of point 1, then point 2, ...),
so a Jacobian has shape ``(..., 3m, nq)`` with ``m = n_segments * points_per_segment``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..robot import RobotSpec
from .kinematics import backbone, check_points_per_segment

__all__ = ["jacobian", "central_jacobian", "exact_jacobian", "JACOBIAN_METHODS", "DEFAULT_EPS"]

JACOBIAN_METHODS = ("central", "exact")

#: Default central-difference step (m): balances truncation (~eps^2 l / d^3) against
#: round-off (~1e-16 l / eps) for the paper's robot; about 1e-9 relative error.
DEFAULT_EPS = 1e-6


def central_jacobian(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = 10,
    eps: float = DEFAULT_EPS,
    method: str = "closed-form",
    ds: float = 1e-3,
) -> np.ndarray:
    """Central differences, all ``2 nq`` perturbed configurations in one vectorized call.

    q: (..., nq) -> J: (..., 3m, nq).  ``method``/``ds`` select the backbone model that is
    differentiated (closed form or ODE).
    """
    eps = float(eps)
    if not np.isfinite(eps) or eps <= 0:
        raise ValueError(f"eps (finite-difference step) must be a positive number of metres, got {eps}")
    pps = check_points_per_segment(points_per_segment)
    q = spec.validate_q(q)
    nq = spec.nq
    delta = np.concatenate([np.eye(nq), -np.eye(nq)]) * eps  # (2nq, nq)
    pts = backbone(spec, q[..., None, :] + delta, pps, method=method, ds=ds)  # (..., 2nq, m, 3)
    flat = pts.reshape(q.shape[:-1] + (2 * nq, -1))
    return np.swapaxes(flat[..., :nq, :] - flat[..., nq:, :], -1, -2) * (0.5 / eps)


def exact_jacobian(spec: RobotSpec, q: ArrayLike, points_per_segment: int = 10, compiled: bool = False) -> np.ndarray:
    """Exact Jacobian of the closed-form backbone from CasADi's algorithmic differentiation.

    q: (..., nq) -> J: (..., 3m, nq).  ``compiled=True`` uses the C-compiled model.
    """
    from .symbolic import compile_model, evaluate, symbolic_model

    model = compile_model(spec, points_per_segment) if compiled else symbolic_model(spec, points_per_segment)
    return evaluate(model.jacobian, spec, q)


def jacobian(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = 10,
    method: str = "central",
    eps: float = DEFAULT_EPS,
) -> np.ndarray:
    """Jacobian of the backbone with respect to the actuation.

    Parameters
    ----------
    spec : RobotSpec
    q : array (..., nq)
    points_per_segment : int
    method : "central" | "exact"
        Batch central differences of the numpy model, or CasADi's exact derivative.
    eps : float
        Central-difference step in metres (``method="central"`` only).

    Returns
    -------
    J : array (..., 3m, nq), rows point by point (x, y, z of point 1, then point 2, ...).
    """
    if method == "central":
        return central_jacobian(spec, q, points_per_segment, eps=eps)
    if method == "exact":
        return exact_jacobian(spec, q, points_per_segment)
    raise ValueError(f"method must be one of {JACOBIAN_METHODS}, got {method!r}")
