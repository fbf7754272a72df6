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

from .sdf import GridSDF

__all__ = [
    "CasadiMatrix",
    "SQRT_EPS",
    "as_casadi_points",
    "casadi_sphere_distance",
    "casadi_capsule_distance",
    "casadi_plane_distance",
    "casadi_grid_sdf",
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


def casadi_grid_sdf(grid: GridSDF, name: str = "grid_sdf") -> ca.Function:
    """A smooth CasADi form of a sampled field: ``x (3, 1) -> (value (1, 1), gradient (3, 1))``.

    The field is the tricubic B-spline on the grid's knots (``ca.Function.bspline``, MX only: it
    cannot be evaluated in an SX graph), C2, so a Newton solve through it gets exact, continuous
    first and second derivatives (the trilinear :class:`GridSDF`'s gradient jumps at cell faces).
    A cubic B-spline whose coefficients are the node values ``v`` smooths: at a node it gives
    ``v + h^2/6 lap(v) + O(h^4)``; the coefficients are the values less one correction step,
    ``c = v - (1/6) sum_axes (second difference of v)``, which leaves an error ``O(h^4)``, exact
    for linear fields (measured on a sphere of radius 8 mm, 4-12 mm from its centre: largest
    value error 7.4e-6, 5.3e-7, 3.4e-8 m at h = 2, 1, 0.5 mm; gradient error 1e-2, 7e-4, 7e-5;
    the trilinear grid's value error 2.1e-4, 5.8e-5, 1.4e-5 m).  The grid is padded by one layer of linear extrapolation
    so the spline covers the grid's whole box.  Outside the box the query is clamped to it and
    the distance to the box subtracted (as :class:`GridSDF` does, smoothed so the gradient is
    finite on the box: ``sqrt(|x - x_c|^2 + SQRT_EPS) - sqrt(SQRT_EPS)``).
    """
    v = np.asarray(grid.values, dtype=float)
    # pad by linear extrapolation: second differences vanish there, and the spline's support
    # (two knots either side of a coefficient) reaches the box's faces
    for ax in range(3):
        lo = 2.0 * np.take(v, [0], axis=ax) - np.take(v, [1], axis=ax)
        hi = 2.0 * np.take(v, [-1], axis=ax) - np.take(v, [-2], axis=ax)
        v = np.concatenate([lo, v, hi], axis=ax)
    c = v.copy()
    for ax in range(3):
        d2 = np.zeros_like(v)
        sl = [slice(None)] * 3
        sl[ax] = slice(1, -1)
        d2[tuple(sl)] = np.diff(v, n=2, axis=ax)
        c -= d2 / 6.0
    h = grid.spacing
    knots = [list(grid.origin[k] + h * np.arange(-3, c.shape[k] + 1)) for k in range(3)]
    # coefficients flat with the first spline dimension fastest (Fortran order)
    spline = ca.Function.bspline(name + "_spline", knots, c.ravel(order="F").tolist(), [3, 3, 3], 1, {})
    x = ca.MX.sym("x", 3)
    lo_box, hi_box = ca.DM(grid.origin), ca.DM(grid.origin + h * (np.array(grid.values.shape) - 1))
    xc = ca.fmin(ca.fmax(x, lo_box), hi_box)
    out = x - xc
    value = spline(xc) - (ca.sqrt(ca.dot(out, out) + SQRT_EPS) - np.sqrt(SQRT_EPS))
    return ca.Function(name, [x], [value, ca.gradient(value, x)], ["x"], ["value", "gradient"])
