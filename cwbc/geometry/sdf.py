"""Obstacles given by a signed-distance function, sampled SDF grids, and the one routine that
takes normals of a signed-distance field.

:class:`SDFObstacle` wraps any vectorized ``fn(points (..., 3)) -> (...)`` (positive in free
space, metres) so a controller can use it wherever it takes an obstacle set; :class:`GridSDF`
is a field sampled on a regular grid and evaluated by trilinear interpolation (a callable, so
``SDFObstacle(grid)`` is an obstacle).

Normals of a field without a closed form are central differences, :func:`fd_normals`, with the
one step :data:`NORMAL_STEP`.  The shapes with analytic normals (spheres, capsules) use those.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from .._checks import check_range
from . import _checks

__all__ = ["NORMAL_STEP", "fd_normals", "SDFObstacle", "GridSDF", "LazyGridSDF"]

#: Step of the central differences of :func:`fd_normals` (m).  1 um is far below the size of
#: any feature of the obstacles and airways modelled here (millimetres), so the truncation
#: error (~ h^2 / r^2, r the radius of curvature) is ~1e-6 relative at r = 1 mm, and far above
#: rounding: for distances of order 0.1 m the quotient's rounding error is ~ 1e-16 0.1 / h = 1e-11.
NORMAL_STEP = 1e-6

#: The six offsets ``+h e_x, +h e_y, +h e_z, -h e_x, -h e_y, -h e_z`` (6, 3).
_STEPS = np.concatenate([np.eye(3), -np.eye(3)]) * NORMAL_STEP


def fd_normals(fn: Callable[[np.ndarray], np.ndarray], points: np.ndarray) -> np.ndarray:
    """Unit normals ``(..., 3)`` of the field ``fn`` at ``points (..., 3)``: the central-difference
    gradient with step :data:`NORMAL_STEP`, divided by its length.

    ``fn`` is called once, on the ``(..., 6, 3)`` offset points.  The gradient points toward
    larger values (away from an obstacle; into the lumen for an airway wall whose distance is
    positive inside).  Where the difference quotient is shorter than 1e-12 (a flat spot, e.g. on
    a ridge of the field) it is divided by 1e-12 instead, so it stays near zero there.
    """
    p = np.asarray(points, dtype=float)
    dd = fn(p[..., None, :] + _STEPS)  # (..., 6)
    grad = (dd[..., :3] - dd[..., 3:]) / (2 * NORMAL_STEP)
    return grad / np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)


class SDFObstacle:
    """A static obstacle given by any vectorized signed-distance function.

    ``fn(points (..., 3)) -> (...)`` returns the signed distance of each point to the obstacle
    surface in metres: positive in free space, negative inside the obstacle.  An airway wall,
    for instance, is "everything outside the lumen": ``fn = lumen radius - distance to the
    centreline``.  ``fn`` must be vectorized over any leading dimensions (it is called once on
    all K T predicted points); it should return finite values.

    Usable wherever an :class:`ObstacleSet` is (the controller's ``obstacles`` argument), with
    ``batch_shape == ()``.

    ``lipschitz`` (> 0) bounds how fast ``fn`` changes, ``|fn(a) - fn(b)| <= lipschitz |a - b|``:
    by default ``fn.lipschitz`` where ``fn`` has one (a :class:`GridSDF` computes its own, see
    :attr:`GridSDF.lipschitz`: a trilinear grid of a 1-Lipschitz field is not 1-Lipschitz), else 1
    (a true signed distance).  The controllers' costs use it to skip points that cannot come
    within the clearance (:func:`cwbc.control.screening.linear_min_distance`), so a field that
    changes faster than it says can have a near point skipped.

    A subclass whose field moves over the horizon (``batch_shape (T,)``) by rigid poses may set
    ``frames = (P (T, 3), R (T, 3, 3))`` (R rotations): its distance at point x in step t is then
    ``fn(P[t] + R[t] x)``, and the costs place the points in the field's frame themselves and call
    ``fn`` directly (the barrier of :func:`cwbc.control.screening.linear_min_distance`).
    """

    frames: tuple[np.ndarray, np.ndarray] | None = None

    batch_shape: tuple[int, ...] = ()
    is_empty = False

    def __init__(
        self, fn: Callable[[np.ndarray], np.ndarray], name: str = "sdf", lipschitz: float | None = None
    ) -> None:
        if not callable(fn):
            raise ValueError(f"fn must be a callable points (..., 3) -> signed distance (...), got {fn!r}")
        self._own_bound = lipschitz is None and hasattr(fn, "clear_radius")  # the field screens itself
        lip = float(getattr(fn, "lipschitz", 1.0) if lipschitz is None else lipschitz)
        if not (math.isfinite(lip) and lip > 0):
            raise ValueError(f"lipschitz must be a finite number > 0 (1 for a signed distance), got {lipschitz!r}")
        self.fn = fn
        self.name = str(name)
        self.lipschitz = lip

    def __repr__(self) -> str:
        return f"SDFObstacle(name={self.name!r})"

    def signed_distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance of every point, ``(..., m, 3)`` -> ``(..., m)``."""
        p = _checks.check_points(points, "points")
        d = self._signed_distance(p)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"{self.name}: the signed-distance function returned NaN or inf")
        return d

    def distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance of points ``(..., 3)`` -> ``(...)`` (a single point (3,) gives ``()``)."""
        p = _checks.check_points(points, "points", min_ndim=1)
        if p.ndim == 1:
            return self.signed_distance(p[None])[0]
        return self.signed_distance(p)

    def normal(self, points: ArrayLike) -> np.ndarray:
        """Unit normals (toward free space) at points ``(..., 3)`` -> ``(..., 3)``, by
        :func:`fd_normals`."""
        p = _checks.check_points(points, "points", min_ndim=1)
        return fd_normals(self._signed_distance, p)

    def linearize(self, points: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """First-order model ``d(x) ~ n . x + b`` of the field about points ``(..., 3)``:
        normals ``n (..., 3)`` (:func:`fd_normals`) and offsets ``b = d(p) - n . p (...)``."""
        p = _checks.check_points(points, "points", min_ndim=1)
        d0 = self._signed_distance(p)
        n = fd_normals(self._signed_distance, p)
        return n, d0 - np.einsum("...i,...i->...", n, p)

    def clear_radius(self, points: np.ndarray, drop: np.ndarray) -> np.ndarray:
        """Radii ``(...)`` within which the distance provably stays above its value at each of
        ``points (..., 3)`` minus ``drop (...)`` (unvalidated; the screen of far points in the
        costs): ``drop / lipschitz``, or the field's own :meth:`GridSDF.clear_radius` where
        ``fn`` has one and no ``lipschitz`` was given (points placed by :attr:`frames` first,
        when given horizon first)."""
        if not self._own_bound:
            return np.asarray(drop / self.lipschitz)
        p = np.asarray(points, dtype=float)
        if self.frames is not None and p.ndim >= 2 and p.shape[0] == self.frames[0].shape[0]:
            P, R = self.frames
            p = np.einsum("tij,t...j->t...i", R, p) + P.reshape((P.shape[0],) + (1,) * (p.ndim - 2) + (3,))
        return np.asarray(self.fn.clear_radius(p, drop))  # type: ignore[attr-defined]

    def min_distance(self, points: ArrayLike) -> np.ndarray:
        """Smallest signed distance over the points, ``(..., m, 3)`` -> ``(...)``."""
        return self.signed_distance(points).min(axis=-1)

    def _signed_distance(self, p: np.ndarray) -> np.ndarray:
        d = np.asarray(self.fn(p), dtype=float)
        if d.shape != p.shape[:-1]:
            raise ValueError(
                f"{self.name}: the signed-distance function must map points {p.shape} to shape "
                f"{p.shape[:-1]}, got {d.shape}"
            )
        return d

    def _min_over_points(self, p: np.ndarray) -> np.ndarray:
        return self._signed_distance(p).min(axis=-1)


class GridSDF:
    """A signed-distance field sampled on a regular grid, evaluated by trilinear interpolation.

    ``origin (3,)`` of node (0, 0, 0), ``spacing`` h (m), ``values (nx, ny, nz)``.  Outside the
    box the value at the nearest box point minus the distance to the box is returned (a lower
    bound of the true value for a 1-Lipschitz field whose region of interest lies in the box:
    conservative for clearance).  Inside, trilinear interpolation of a 1-Lipschitz field errs
    by at most ``sqrt(3) h / 2``; on a smooth surface (the part a clearance test needs) the
    error is second order, ~ ``h^2 / (8 r)`` for a surface of radius of curvature r (0.02 mm at
    h = 1.5 mm, r = 12 mm).  Callable on points ``(..., 3)`` -> ``(...)``.

    :attr:`lipschitz` bounds how fast the lookup changes (what a screen of far points needs):
    trilinear interpolation of a 1-Lipschitz field is only sqrt(3)-Lipschitz in the worst case
    (a cell whose three edges from one corner all rise by h), so the grid computes its bound
    from its values.
    """

    _lip: float | None = None
    _lift: float = 0.0  # added to every value (:meth:`raised`)

    def __init__(
        self, origin: ArrayLike, spacing: float, values: ArrayLike, source_lipschitz: float | None = None
    ) -> None:
        if source_lipschitz is not None:
            src = float(source_lipschitz)
            if not (math.isfinite(src) and src > 0):
                raise ValueError(f"source_lipschitz must be a finite number > 0 or None, got {source_lipschitz!r}")
            source_lipschitz = src
        #: Lipschitz constant of the field the node values sample, where known (None: unknown)
        self.source_lipschitz = source_lipschitz
        self.origin = np.asarray(origin, dtype=float).reshape(3)
        self.spacing = float(spacing)
        if not (math.isfinite(self.spacing) and self.spacing > 0):
            raise ValueError(f"spacing must be a finite number > 0 m, got {spacing!r}")
        self.values = np.ascontiguousarray(values, dtype=float)
        if self.values.ndim != 3 or min(self.values.shape) < 2:
            raise ValueError(f"values must be a 3-D grid with >= 2 nodes per axis, got shape {self.values.shape}")
        self._flat = self.values.reshape(-1)
        nx, ny, nz = self.values.shape
        self._strides = np.array([ny * nz, nz, 1])
        self._hi = self.origin + self.spacing * (np.array(self.values.shape) - 1)
        self._gmax = np.array(self.values.shape, dtype=float) - 1.0  # the box in grid units
        self._imax = np.array(self.values.shape) - 2  # the last cell's first node per axis
        self._origin_col, self._gmax_col, self._imax_col = (
            self.origin[:, None],
            self._gmax[:, None],
            self._imax[:, None],
        )
        # flat offsets of the 8 corners of a cell, (dx, dy, dz) in binary order (000, 001, ..., 111)
        self._corners = (np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) @ self._strides).astype(
            np.intp
        )

    @classmethod
    def sample(
        cls,
        fn: Callable[[np.ndarray], np.ndarray],
        lo: ArrayLike,
        hi: ArrayLike,
        spacing: float,
        source_lipschitz: float | None = None,
    ) -> GridSDF:
        """The field ``fn`` (points ``(N, 3)`` -> ``(N,)``) sampled at the nodes ``lo + spacing
        (i, j, k)`` of the smallest grid with origin ``lo`` that covers the box ``[lo, hi]`` (m);
        ``fn`` is called once on all nodes.  ``source_lipschitz``: ``fn``'s Lipschitz constant
        where known (1 for a signed distance), for :meth:`clear_radius`."""
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing must be a finite number > 0 m, got {spacing!r}")
        lo = _checks.vec3(lo, "lo")
        hi = _checks.vec3(hi, "hi")
        if np.any(hi <= lo):
            raise ValueError(f"hi must exceed lo on every axis, got lo {lo.tolist()} and hi {hi.tolist()}")
        n = np.ceil((hi - lo) / h).astype(int) + 1
        axes = [lo[k] + h * np.arange(n[k]) for k in range(3)]
        P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = np.asarray(fn(P), dtype=float).reshape(tuple(n))
        return cls(lo, h, values, source_lipschitz)

    def __call__(self, points: ArrayLike) -> np.ndarray:
        """Trilinear value at points ``(..., 3)`` -> ``(...)`` (unvalidated; :meth:`distance`
        validates).  One gather of the 8 corner values of every point's cell, ``(8, N)``; outside
        the box the value at the nearest box point minus the distance to the box.  The grid
        coordinates are held coordinate-major, ``(3, N)``, so that every step runs over
        contiguous rows (4x faster for 10^4 points than ``(N, 3)``, whose per-axis reductions
        and products are strided; the same arithmetic, bit for bit)."""
        p = np.asarray(points, dtype=float)
        g = np.array(p.reshape(-1, 3).T, order="C")  # (3, N), a copy (the caller's points stay)
        return self._trilinear(g).reshape(p.shape[:-1])

    def at_columns(self, points: np.ndarray) -> np.ndarray:
        """:meth:`__call__` of points given coordinate-major, ``(3, ...)`` -> ``(...)`` (the
        same values; for callers that form their points that way, to save two transposes)."""
        p = np.asarray(points, dtype=float)
        return self._trilinear(p.reshape(3, -1) - self._origin_col, True).reshape(p.shape[1:])

    def _trilinear(self, g: np.ndarray, shifted: bool = False) -> np.ndarray:
        """The lookup of points ``g (3, N)`` (C order; overwritten): metres, or already minus
        the origin when ``shifted``."""
        if not shifted:
            g -= self._origin_col
        g /= self.spacing  # grid coordinates
        inside = bool((g >= 0.0).all() and (g <= self._gmax_col).all())
        gc = g if inside else np.minimum(np.maximum(g, 0.0), self._gmax_col)  # the nearest point of the box
        i = gc.astype(np.intp)  # gc >= 0: truncation is the floor
        np.minimum(i, self._imax_col, out=i)
        f = gc - i  # (3, N) in [0, 1]
        base = i[0] * self._strides[0]
        base += i[1] * self._strides[1]
        base += i[2]
        v = self._corner_values(self._corners[:, None] + base)  # (8, N), corners (dx, dy, dz) binary
        a, b = v[0::2], v[1::2]
        b -= a
        b *= f[2]
        b += a  # along z: (4, N) for (dx, dy) = 00, 01, 10, 11
        a, c = b[0::2], b[1::2]
        c -= a
        c *= f[1]
        c += a  # along y: (2, N) for dx = 0, 1
        out = c[1] - c[0]
        out *= f[0]
        out += c[0]
        if not inside:
            d = np.ascontiguousarray((gc - g).T)  # (N, 3), the offsets to the box
            out -= self.spacing * np.sqrt(np.einsum("ni,ni->n", d, d))
        if self._lift:
            out += self._lift
        return out

    def _corner_values(self, idx: np.ndarray) -> np.ndarray:
        """The values at flat node indices ``idx`` (a new array)."""
        v: np.ndarray = self._flat[idx]
        return v

    def translated(self, offset: ArrayLike) -> GridSDF:
        """The same field moved by ``offset (3,)`` m: its value at ``p + offset`` is this
        field's at ``p``.  A view: the node values (and, for a :class:`LazyGridSDF`, the nodes
        computed so far and the fill) are shared, only the origin moves."""
        view = copy.copy(self)
        o = self.origin + _checks.vec3(offset, "offset")
        view.origin, view._hi, view._origin_col = o, self._hi + (o - self.origin), o[:, None]
        return view

    def raised(self, lift: float) -> GridSDF:
        """The field plus ``lift`` (m) everywhere: every point seems that much farther from the
        surface, so a clearance test of threshold ``c`` on it is that of ``c - lift`` on this
        field.  A view like :meth:`translated` (the nodes and the fill are shared); its
        Lipschitz bound and :meth:`clear_radius` are this field's (a constant does not change
        how fast it varies)."""
        view = copy.copy(self)
        view._lift = self._lift + check_range(lift, "lift", unit="m")
        return view

    @property
    def lipschitz(self) -> float:
        """A Lipschitz constant of the lookup everywhere, ``|f(a) - f(b)| <= L |a - b|``:
        ``sqrt(L_box^2 + 1)``, with ``L_box`` that of the trilinear interpolant inside the box
        (:meth:`interior_lipschitz`) and the 1 of the distance to the box outside it (``f(p) =
        F(P p) - |p - P p|``, P the projection onto the box, whose two parts move orthogonally
        enough: ``|dP|^2 + |d(p - P p)|^2 <= |dp|^2``).  Computed once."""
        if self._lip is None:
            self._lip = math.sqrt(self.interior_lipschitz() ** 2 + 1.0)
        return self._lip

    def clear_radius(self, points: np.ndarray, drop: np.ndarray) -> np.ndarray:
        """Radii ``(...)`` within which the lookup provably stays above its value at each of
        ``points (..., 3)`` minus ``drop (...)``: ``drop / lipschitz`` everywhere, and, where the
        field the nodes sample is ``L``-Lipschitz (:attr:`source_lipschitz`), also
        ``(drop - sqrt(3) h L) / L`` for balls inside the box: interpolation stays within ``eps =
        sqrt(3) h L / 2`` of that field (the weighted distance to a cell's corners is largest at
        its centre), so two lookups differ by at most ``L |a - b| + 2 eps`` -- an additive slack,
        far smaller than a factor of up to 2 on the reach when that is a few centimetres."""
        drop = np.asarray(drop, dtype=float)
        r = drop / self.lipschitz
        L = self.source_lipschitz
        if L is None:
            return r
        p = np.asarray(points, dtype=float)
        room = np.minimum(p - self.origin, self._hi - p).min(axis=-1)  # distance to the box's faces (< 0 outside)
        return np.maximum(r, np.minimum((drop - math.sqrt(3.0) * self.spacing * L) / L, room))

    def interior_lipschitz(self) -> float:
        """Lipschitz constant of the interpolant inside the box: in a cell, the derivative along
        an axis is a bilinear blend of the differences along that axis's four parallel edges
        over h, so ``|grad f| <= sqrt(sum over the axes of (largest |edge difference| / h)^2)``;
        the largest over the cells (x-slabs at a time, to bound the memory)."""
        v, h = self.values, self.spacing
        worst = 0.0
        for a in range(0, v.shape[0] - 1, 32):
            s = v[a : min(a + 33, v.shape[0])]  # 33 x-planes: 32 cells deep
            ex = np.abs(np.diff(s, axis=0))  # (cx + 1 planes - 1, ny, nz)
            ey = np.abs(np.diff(s, axis=1))
            ez = np.abs(np.diff(s, axis=2))
            mx = np.maximum(np.maximum(ex[:, :-1, :-1], ex[:, 1:, :-1]), np.maximum(ex[:, :-1, 1:], ex[:, 1:, 1:]))
            my = np.maximum(np.maximum(ey[:-1, :, :-1], ey[1:, :, :-1]), np.maximum(ey[:-1, :, 1:], ey[1:, :, 1:]))
            mz = np.maximum(np.maximum(ez[:-1, :-1], ez[1:, :-1]), np.maximum(ez[:-1, 1:], ez[1:, 1:]))
            worst = max(worst, float((mx * mx + my * my + mz * mz).max()))
        return math.sqrt(worst) / h

    def distance(self, points: ArrayLike) -> np.ndarray:
        """Interpolated signed distance of points ``(..., 3)`` -> ``(...)`` (validated)."""
        return self(_checks.check_points(points, "points", min_ndim=1))

    def normal(self, points: ArrayLike) -> np.ndarray:
        """Unit normals (toward larger values) at points ``(..., 3)`` -> ``(..., 3)``, by
        :func:`fd_normals`."""
        return fd_normals(self, _checks.check_points(points, "points", min_ndim=1))


class LazyGridSDF(GridSDF):
    """A :class:`GridSDF` whose node values are computed when a lookup first needs them.

    ``shape (nx, ny, nz)`` nodes from ``origin`` at ``spacing``; ``fill(nodes (n,)) -> (idx (k,),
    values (k,))`` computes (at least) the flat nodes asked for and returns what it computed.
    A lookup gathers the 8 corners of every point's cell as :class:`GridSDF` does; where some
    were never computed, it asks ``fill`` for them first, so a lookup gives what the full grid
    gives as long as ``fill``'s value of a node does not depend on the nodes asked for with it
    (:class:`cwbc.broncho.airway.sdf.GridFill` is such a fill).  A trial along one route of
    the airway looks up a small part of a grid of millions of nodes (its box around the route
    is mostly tissue), so this saves most of the build.  ``source_lipschitz`` (default 1: a
    signed distance) is the Lipschitz constant of the field ``fill`` samples; the grid's
    :attr:`lipschitz` is then the worst case of its interpolation, ``sqrt(3 L^2 + 1)`` (its values
    are not known up front).  :attr:`values` holds zeros where
    nothing was computed yet; :meth:`fill_all` computes the rest.  Memory: the value array
    (float64) and one flag byte per node, their pages taken as they are written.
    """

    def __init__(
        self,
        origin: ArrayLike,
        spacing: float,
        shape: tuple[int, int, int],
        fill: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        source_lipschitz: float = 1.0,
    ) -> None:
        src = float(source_lipschitz)
        if not (math.isfinite(src) and src > 0):
            raise ValueError(f"source_lipschitz must be a finite number > 0, got {source_lipschitz!r}")
        # the values are not known up front: the worst case of trilinear interpolation of a field
        # with this constant (each edge differs by at most src h), sqrt(3) src inside the box
        self._lip = math.sqrt(3.0 * src * src + 1.0)
        n = tuple(int(k) for k in shape)
        if len(n) != 3:
            raise ValueError(f"shape must be 3 node counts (nx, ny, nz), got {shape!r}")
        if not callable(fill):
            raise ValueError(f"fill must be a callable flat node indices -> (indices, values), got {fill!r}")
        super().__init__(origin, spacing, np.zeros(n), src)  # zeros: pages are allocated as written
        self._fill = fill
        self._done = np.zeros(self._flat.shape[0], dtype=bool)
        self.computed = 0  # nodes computed so far

    def _corner_values(self, idx: np.ndarray) -> np.ndarray:
        done = self._done[idx]
        if not done.all():  # (one pass where everything is computed, the usual case)
            self._compute(np.unique(idx[~done]))
        v: np.ndarray = self._flat[idx]
        return v

    def _compute(self, nodes: np.ndarray) -> None:
        k, vals = self._fill(nodes)
        k = np.asarray(k, dtype=np.intp)
        new = ~self._done[k]
        self._flat[k[new]] = np.asarray(vals, dtype=float)[new]  # a value once written stays
        self._done[k[new]] = True
        self.computed += int(np.count_nonzero(new))
        if not self._done[nodes].all():
            raise RuntimeError("LazyGridSDF: fill did not compute every node it was asked for")

    def fill_all(self) -> np.ndarray:
        """Compute every node not computed yet; returns :attr:`values`."""
        if not self._done.all():
            self._compute(np.flatnonzero(~self._done))
        return self.values
