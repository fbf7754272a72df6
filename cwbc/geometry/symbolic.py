"""CasADi forms of the obstacle distances, for the gradient MPC's clearance constraints.

Points are CasADi column vectors ``(3, 1)`` or matrices ``(3, n)`` (one point per column, SX or
MX); obstacle data (centres, end points, radii, ``1 / |b - a|^2``) may be numbers or CasADi
symbols (the MPC passes them as NLP parameters).  A (3, n) input gives a (1, n) row: column i is
the expression of column i built alone, so the graph of a point does not depend on how many
points are passed with it.

The square root is smoothed, ``sqrt(|d|^2 + SQRT_EPS)``, so that its derivative stays finite
at ``d = 0`` (IPOPT evaluates the Jacobian there when a point crosses a sphere centre); the
smoothing shifts a distance by at most ``sqrt(SQRT_EPS) = 1e-9`` m.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeAlias

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "CasadiMatrix",
    "SQRT_EPS",
    "as_casadi_points",
    "casadi_sphere_distance",
    "casadi_capsule_distance",
    "casadi_plane_distance",
]

#: Smoothing added under the square root of the CasADi distances (m^2).
SQRT_EPS = 1e-18

_CASADI = (ca.SX, ca.MX, ca.DM)

#: A CasADi matrix: symbolic (SX, MX) or numeric (DM).  ``Any`` for the type checker: CasADi's
#: stubs overload every operation per class (SX with SX, MX with MX), so one function written
#: for all three does not type-check against ``Union[ca.SX, ca.MX, ca.DM]``.
CasadiMatrix: TypeAlias = Any
#: What the distance functions take as obstacle data: numbers or CasADi values.
_Value: TypeAlias = CasadiMatrix | ArrayLike


def as_casadi_points(p: _Value) -> CasadiMatrix:
    """``p`` as a CasADi matrix with 3 rows (numbers become a DM); ``ValueError`` otherwise."""
    if not isinstance(p, _CASADI):
        try:
            p = ca.DM(np.asarray(p, dtype=float).reshape(3, -1) if np.ndim(p) == 1 else np.asarray(p, dtype=float))
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"points must be a CasADi SX/MX/DM with 3 rows, got {type(p).__name__}") from None
    if p.size1() != 3:
        raise ValueError(f"points must have 3 rows (one point per column, metres), got shape {p.shape}")
    return p


def _columns(p: _Value, fn: Callable[[CasadiMatrix], CasadiMatrix]) -> CasadiMatrix:
    p = as_casadi_points(p)
    if p.size2() == 1:
        return fn(p)
    return ca.horzcat(*[fn(p[:, i]) for i in range(p.size2())])


def _const(v: _Value) -> CasadiMatrix | float:
    """Numbers as a CasADi DM (column for a 3-vector); CasADi values unchanged."""
    if isinstance(v, _CASADI):
        return v
    arr = np.asarray(v, dtype=float)
    return ca.DM(arr.reshape(3, 1)) if arr.size == 3 else float(arr)


def _sphere(x: CasadiMatrix, c: CasadiMatrix | float, r: CasadiMatrix | float) -> CasadiMatrix:
    d = x - c
    return ca.sqrt(ca.dot(d, d) + SQRT_EPS) - r


def _capsule(
    x: CasadiMatrix,
    a: CasadiMatrix | float,
    b: CasadiMatrix | float,
    inv_l2: CasadiMatrix | float,
    r: CasadiMatrix | float,
) -> CasadiMatrix:
    ab = b - a
    t = ca.fmin(ca.fmax(ca.dot(x - a, ab) * inv_l2, 0.0), 1.0)
    d = x - a - t * ab
    return ca.sqrt(ca.dot(d, d) + SQRT_EPS) - r


def casadi_sphere_distance(p: _Value, center: _Value, radius: _Value) -> CasadiMatrix:
    """Signed distance ``sqrt(|p - c|^2 + SQRT_EPS) - radius`` of points ``p`` (3, 1) or (3, n)
    to a sphere; ``center`` (3,) or (3, 1), ``radius`` scalar, numbers or CasADi.  Returns
    (1, 1) or (1, n)."""
    c, r = _const(center), _const(radius)
    return _columns(p, lambda x: _sphere(x, c, r))


def casadi_capsule_distance(p: _Value, a: _Value, b: _Value, inv_l2: _Value, radius: _Value) -> CasadiMatrix:
    """Signed distance of points ``p`` (3, 1) or (3, n) to the capsule of segment ``a``-``b``
    and ``radius``: ``t = clip((p - a) . (b - a) inv_l2, 0, 1)``, ``d = p - a - t (b - a)``,
    ``sqrt(|d|^2 + SQRT_EPS) - radius``.  ``inv_l2`` is ``1 / |b - a|^2`` (0 for a degenerate
    segment; :func:`cwbc.geometry.segment_inv_length2` computes it from numbers).  Returns
    (1, 1) or (1, n)."""
    a_, b_, il, r = _const(a), _const(b), _const(inv_l2), _const(radius)
    return _columns(p, lambda x: _capsule(x, a_, b_, il, r))


def casadi_plane_distance(p: _Value, normal: _Value, offset: _Value) -> CasadiMatrix:
    """The half-space distance ``normal . p + offset`` of points ``p`` (3, 1) or (3, n): the
    first-order model of a signed-distance field about a point (see
    :meth:`cwbc.geometry.SDFObstacle.linearize`).  Returns (1, 1) or (1, n)."""
    n, b = _const(normal), _const(offset)
    return _columns(p, lambda x: ca.dot(n, x) + b)
