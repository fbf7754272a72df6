"""Sets of spheres and capsules, static or moving over a horizon, with vectorized distances.

The distance to a set is the minimum of the signed distances (see :mod:`.primitives`) over its
obstacles.

Obstacles may move.  An :class:`ObstacleSet` stores its positions with a *batch
shape* ``B`` in front of the obstacle axis: sphere centres ``(*B, ks, 3)``, capsule end
points ``(*B, kc, 3)``; radii are per obstacle, ``(ks,)`` and ``(kc,)``.  ``B = ()``
is a static set; ``B = (T,)`` gives one position per step of a horizon of length T.
Points passed to :meth:`ObstacleSet.signed_distance` have shape ``(..., *B, m, 3)``
(their leading dimensions must broadcast against ``B``), e.g. ``(K, T, m, 3)``
backbones of K sampled rollouts against a set with ``B = (T,)``.  Everything is one
vectorized numpy expression: no Python loop over points, samples or time steps.

This is the distance code of the controllers: the MPPI cost (:mod:`cwbc.control.costs`) and
the gradient MPC (through the CasADi forms of :mod:`.symbolic`, fed with this set's arrays).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import TypeAlias

import casadi as ca
import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from ._checks import check_points as _check_points
from ._checks import frozen as _frozen
from ._checks import positions as _positions
from ._checks import radii as _radii
from ._checks import unit as _unit
from .primitives import Capsule, Sphere, segment_inv_length2
from .sdf import SDFObstacle
from .symbolic import CasadiMatrix, casadi_capsule_distance, casadi_sphere_distance

__all__ = ["ObstacleSet", "ObstacleLike", "as_obstacle_set", "min_expanded_sphere_distance"]


def min_expanded_sphere_distance(pc: np.ndarray, pp: ArrayLike, cc: ArrayLike, radius: float) -> np.ndarray:
    """Smallest signed distance to one sphere over the points, from the expansion
    ``|p - c|^2 = |p|^2 - 2 p.c + |c|^2``: ``sqrt(max(min_m(pp - 2 pc) + cc, 0)) - radius``.

    pc : ``p . c`` (..., m), overwritten (the work array); pp : ``|p|^2``, broadcast against pc;
    cc : ``|c|^2``, broadcast against ``(...)``; radius (m).  Returns ``(...)``.  The square
    root is taken only after the minimum over the points (it is monotone), and no
    ``(..., m, 3)`` difference array is formed: the fast path for large batches of points.
    """
    pc *= -2.0
    pc += pp
    d = np.asarray(pc.min(axis=-1))
    d += cc
    np.maximum(d, 0.0, out=d)
    np.sqrt(d, out=d)
    d -= radius
    return d


class ObstacleSet:
    """A set of spheres and capsules whose positions may change over a horizon.

    Parameters
    ----------
    sphere_centers : array (*B, ks, 3), optional
        Sphere centres, metres.
    sphere_radii : array (ks,) or scalar
        Sphere radii (>= 0), metres.
    capsule_a, capsule_b : arrays (*B, kc, 3), optional
        Capsule segment end points, metres.
    capsule_radii : array (kc,) or scalar
        Capsule radii (>= 0), metres.

    The batch shapes ``B`` of spheres and capsules must broadcast together; the set's
    :attr:`batch_shape` is their broadcast.  An empty set (no obstacle) is allowed and
    gives ``+inf`` distances.  The set is immutable: its arrays are read-only and assigning an
    attribute raises :class:`dataclasses.FrozenInstanceError`.
    """

    #: Sphere centres ``(*B, ks, 3)`` and radii ``(ks,)`` (``(0, 3)`` and ``(0,)`` without spheres).
    sphere_centers: npt.NDArray[np.float64]
    sphere_radii: npt.NDArray[np.float64]
    #: Capsule end points ``(*B, kc, 3)`` (broadcast to one shape) and radii ``(kc,)``.
    capsule_a: npt.NDArray[np.float64]
    capsule_b: npt.NDArray[np.float64]
    capsule_radii: npt.NDArray[np.float64]
    batch_shape: tuple[int, ...]
    _ab: npt.NDArray[np.float64]  # capsule_b - capsule_a
    _inv_L2: npt.NDArray[np.float64]  # 1 / |b - a|^2, (*B, kc)

    def __init__(
        self,
        sphere_centers: ArrayLike | None = None,
        sphere_radii: ArrayLike | None = None,
        capsule_a: ArrayLike | None = None,
        capsule_b: ArrayLike | None = None,
        capsule_radii: ArrayLike | None = None,
    ) -> None:
        # spheres
        if sphere_centers is None:
            if sphere_radii is not None and np.size(sphere_radii) > 0:
                raise ValueError("sphere_radii given without sphere_centers")
            sc = np.zeros((0, 3))
            sr = np.zeros(0)
        else:
            sc = _positions(sphere_centers, "sphere_centers")
            if sphere_radii is None:
                raise ValueError("sphere_radii is required with sphere_centers (one radius per sphere, metres)")
            sr = _radii(sphere_radii, sc.shape[-2], "sphere_radii")
        # capsules
        if capsule_a is None and capsule_b is None:
            if capsule_radii is not None and np.size(capsule_radii) > 0:
                raise ValueError("capsule_radii given without capsule_a / capsule_b")
            ca = cb = np.zeros((0, 3))
            cr = np.zeros(0)
        else:
            if capsule_a is None or capsule_b is None:
                raise ValueError("capsules need both capsule_a and capsule_b (end points, shape (*B, kc, 3))")
            ca = _positions(capsule_a, "capsule_a")
            cb = _positions(capsule_b, "capsule_b")
            if ca.shape[-2] != cb.shape[-2]:
                raise ValueError(
                    f"capsule_a and capsule_b must hold the same number of capsules, "
                    f"got {ca.shape[-2]} and {cb.shape[-2]}"
                )
            try:
                bab = np.broadcast_shapes(ca.shape, cb.shape)
            except ValueError:
                raise ValueError(
                    f"capsule_a {ca.shape} and capsule_b {cb.shape} batch shapes do not broadcast"
                ) from None
            ca = np.broadcast_to(ca, bab)
            cb = np.broadcast_to(cb, bab)
            if capsule_radii is None:
                raise ValueError("capsule_radii is required with capsules (one radius per capsule, metres)")
            cr = _radii(capsule_radii, ca.shape[-2], "capsule_radii")
        try:
            batch = np.broadcast_shapes(sc.shape[:-2], ca.shape[:-2])
        except ValueError:
            raise ValueError(
                f"sphere batch shape {sc.shape[:-2]} and capsule batch shape {ca.shape[:-2]} do not broadcast"
            ) from None
        init = object.__setattr__
        init(self, "sphere_centers", _frozen(sc))
        init(self, "sphere_radii", _frozen(sr))
        init(self, "capsule_a", _frozen(ca))
        init(self, "capsule_b", _frozen(cb))
        init(self, "capsule_radii", _frozen(cr))
        init(self, "batch_shape", tuple(int(b) for b in batch))
        init(self, "_ab", _frozen(cb - ca))
        init(self, "_inv_L2", _frozen(segment_inv_length2(ca, cb)))

    def __setattr__(self, name: str, value: object) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}: an ObstacleSet is immutable")

    def __delattr__(self, name: str) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot delete field {name!r}: an ObstacleSet is immutable")

    # ------------------------------------------------------------------ info
    @property
    def n_spheres(self) -> int:
        return int(self.sphere_radii.shape[0])

    @property
    def n_capsules(self) -> int:
        return int(self.capsule_radii.shape[0])

    def __len__(self) -> int:
        return self.n_spheres + self.n_capsules

    @property
    def is_empty(self) -> bool:
        return len(self) == 0

    @property
    def capsule_inv_length2(self) -> np.ndarray:
        """``1 / |b - a|^2`` per capsule, ``(*B, kc)`` (0 for a degenerate capsule): the
        parameter :func:`~cwbc.geometry.casadi_capsule_distance` takes."""
        return self._inv_L2

    def __repr__(self) -> str:
        return f"ObstacleSet(n_spheres={self.n_spheres}, n_capsules={self.n_capsules}, batch_shape={self.batch_shape})"

    # ---------------------------------------------------------- constructors
    @classmethod
    def empty(cls) -> ObstacleSet:
        return cls()

    @classmethod
    def from_shapes(cls, shapes: Iterable[Sphere | Capsule]) -> ObstacleSet:
        """A static set (``batch_shape == ()``) from :class:`Sphere` / :class:`Capsule` objects."""
        spheres, capsules = [], []
        for i, s in enumerate(shapes):
            if isinstance(s, Sphere):
                spheres.append(s)
            elif isinstance(s, Capsule):
                capsules.append(s)
            else:
                raise ValueError(f"obstacles[{i}] must be a Sphere or a Capsule, got {type(s).__name__}")
        kw: dict[str, np.ndarray] = {}
        if spheres:
            kw["sphere_centers"] = np.stack([s.center for s in spheres])
            kw["sphere_radii"] = np.array([s.radius for s in spheres])
        if capsules:
            kw["capsule_a"] = np.stack([c.a for c in capsules])
            kw["capsule_b"] = np.stack([c.b for c in capsules])
            kw["capsule_radii"] = np.array([c.radius for c in capsules])
        return cls(**kw)

    @classmethod
    def moving_spheres(cls, centers: ArrayLike, radii: ArrayLike) -> ObstacleSet:
        """Spheres with centres ``(*B, ks, 3)`` (e.g. ``(T, ks, 3)`` over a horizon), radii ``(ks,)``."""
        return cls(sphere_centers=centers, sphere_radii=radii)

    # -------------------------------------------------------------- slicing
    def at(self, index: int) -> ObstacleSet:
        """The static set at step ``index`` of the first batch axis (requires ``batch_shape != ()``);
        a set whose arrays are broadcast along that axis is sliced consistently."""
        if not self.batch_shape:
            return self
        n = self.batch_shape[0]
        if not -n <= index < n:
            raise ValueError(f"index must be in [{-n}, {n - 1}] for batch_shape {self.batch_shape}, got {index}")

        def take(arr: np.ndarray) -> np.ndarray:
            full = np.broadcast_to(arr, self.batch_shape + arr.shape[-2:])
            return full[index]

        kw: dict[str, np.ndarray] = {}
        if self.n_spheres:
            kw.update(sphere_centers=take(self.sphere_centers), sphere_radii=self.sphere_radii)
        if self.n_capsules:
            kw.update(capsule_a=take(self.capsule_a), capsule_b=take(self.capsule_b), capsule_radii=self.capsule_radii)
        return ObstacleSet(**kw)

    # ------------------------------------------------------------- distances
    def distances(self, points: ArrayLike) -> np.ndarray:
        """Signed distance of every point to every obstacle.

        points: ``(..., m, 3)`` whose leading dimensions broadcast against :attr:`batch_shape`.
        Returns ``(..., m, ks + kc)``: spheres first, then capsules.
        """
        p = _check_points(points, "points")
        self._check_batch(p)
        return self._distances(p)

    def signed_distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance of every point to the set (minimum over obstacles), shape ``(..., m)``.

        points: ``(..., m, 3)`` whose leading dimensions broadcast against :attr:`batch_shape`.
        ``+inf`` for an empty set.
        """
        p = _check_points(points, "points")
        self._check_batch(p)
        return self._signed_distance(p)

    def min_distance(self, points: ArrayLike) -> np.ndarray:
        """Smallest signed distance over the points, shape ``(...)`` for points ``(..., m, 3)``."""
        return self.signed_distance(points).min(axis=-1)

    def distance(self, points: ArrayLike) -> np.ndarray:
        """Signed distance of points to the set (minimum over obstacles), ``(..., 3)`` -> ``(...)``.

        The same as :meth:`signed_distance` (points ``(..., *B, m, 3)`` for a moving set); a
        static set also takes a single point ``(3,)``.
        """
        p = _check_points(points, "points", min_ndim=2 if self.batch_shape else 1)
        if p.ndim == 1:
            return self._signed_distance(p[None])[0]
        self._check_batch(p)
        return self._signed_distance(p)

    def normal(self, points: ArrayLike) -> np.ndarray:
        """Outward unit normal of the nearest obstacle, points ``(..., *B, m, 3)`` -> same shape.

        The gradient of :meth:`signed_distance`, analytic: from a sphere's centre or a capsule's
        closest axis point toward the point.  At a tie the first nearest obstacle (spheres
        before capsules) gives it; zero on a sphere centre or capsule axis and for an empty set.
        A static set also takes a single point ``(3,)``.
        """
        p = _check_points(points, "points", min_ndim=2 if self.batch_shape else 1)
        if p.ndim == 1:
            return self.normal(p[None])[0]
        self._check_batch(p)
        offsets = self._offsets(p)
        if not offsets:
            return np.zeros(p.shape)
        d = self._distances(p)  # (..., m, k)
        lead = d.shape[:-1]
        v = np.concatenate([np.broadcast_to(x, lead + x.shape[-2:]) for x in offsets], axis=-2)
        j = d.argmin(axis=-1)[..., None, None]  # (..., m, 1, 1)
        return _unit(np.take_along_axis(v, j, axis=-2)[..., 0, :])

    def casadi_distance(self, p: CasadiMatrix, step: int = 0) -> CasadiMatrix:
        """CasADi signed distances of points ``p`` (SX/MX/DM, (3, 1) or (3, n)) to every
        obstacle: ``(ks + kc, n)``, spheres first, as :meth:`distances` orders them.

        A moving set (``batch_shape == (T,)``) is taken at horizon step ``step``.  The rows are
        :func:`~cwbc.geometry.casadi_sphere_distance` and
        :func:`~cwbc.geometry.casadi_capsule_distance` with this set's numbers (``1 / |b - a|^2``
        included), the expressions of the gradient MPC.
        """
        if len(self.batch_shape) > 1:
            raise ValueError(f"casadi_distance needs a static set or batch shape (T,), got {self.batch_shape}")
        s = self.at(step) if self.batch_shape else self
        rows = [casadi_sphere_distance(p, s.sphere_centers[j], s.sphere_radii[j]) for j in range(s.n_spheres)]
        rows += [
            casadi_capsule_distance(p, s.capsule_a[j], s.capsule_b[j], s._inv_L2[j], s.capsule_radii[j])
            for j in range(s.n_capsules)
        ]
        if not rows:
            return ca.DM(0, p.shape[1] if hasattr(p, "shape") and len(p.shape) == 2 else 1)
        return ca.vertcat(*rows)

    def min_over_points(self, points: ArrayLike) -> np.ndarray:
        """Smallest signed distance over the points and obstacles, ``(..., m, 3)`` -> ``(...)``.

        The same value as ``signed_distance(points).min(-1)``, computed for speed on large
        batches (e.g. K T rollout backbones): sphere distances through
        ``|p|^2 - 2 p.c + |c|^2`` (no (..., m, k, 3) array), one sphere at a time, and the
        square root only after the minimum over the points.
        """
        p = _check_points(points, "points")
        self._check_batch(p)
        return self._min_over_points(p)

    def _min_over_points(self, p: np.ndarray) -> np.ndarray:
        """Unchecked :meth:`min_over_points`."""
        out = None
        if self.n_spheres:
            pp = np.einsum("...mi,...mi->...m", p, p)  # (..., m)
            c = self.sphere_centers  # (*B, ks, 3)
            cc = np.einsum("...ki,...ki->...k", c, c)  # (*B, ks)
            for j in range(self.n_spheres):  # obstacles are few; points and samples vectorized
                cj = c[..., j, :]  # (*B, 3)
                d2 = np.einsum("...mi,...i->...m", p, cj)  # (..., m), contiguous
                dj = min_expanded_sphere_distance(d2, pp, cc[..., j], self.sphere_radii[j])
                out = dj if out is None else np.minimum(out, dj, out=out)
        if self.n_capsules:
            dc = self._capsules_min_over_points(p)
            out = dc if out is None else np.minimum(out, dc)
        if out is None:
            return np.full(p.shape[:-2], np.inf)
        return out

    def _capsules_min_over_points(self, p: np.ndarray) -> np.ndarray:
        """Smallest signed distance to the capsules over the points, ``(..., m, 3)`` -> ``(...)``,
        unchecked (requires capsules)."""
        out: np.ndarray | None = None
        for j in range(self.n_capsules):  # obstacles are few; points and samples vectorized
            a = self.capsule_a[..., j, None, :]  # (*B, 1, 3)
            ab = self._ab[..., j, None, :]
            ap = p - a  # (..., m, 3)
            t = np.einsum("...i,...i->...", ap, np.broadcast_to(ab, ap.shape)) * self._inv_L2[..., j, None]
            np.clip(t, 0.0, 1.0, out=t)
            ap -= t[..., None] * ab
            d = np.sqrt(np.einsum("...i,...i->...", ap, ap).min(axis=-1)) - self.capsule_radii[j]
            out = d if out is None else np.minimum(out, d)
        if out is None:
            raise ValueError("the set has no capsule")
        return out

    def _check_batch(self, p: np.ndarray) -> None:
        nb = len(self.batch_shape)
        lead = p.shape[:-2]
        try:
            np.broadcast_shapes(lead[len(lead) - min(nb, len(lead)) :], self.batch_shape)
        except ValueError:
            raise ValueError(
                f"points batch dimensions {lead} do not broadcast against the obstacle set's "
                f"batch shape {self.batch_shape}: pass points of shape (..., *{self.batch_shape}, m, 3)"
            ) from None

    def _offsets(self, p: np.ndarray) -> list[np.ndarray]:
        """Vectors from the closest point of each obstacle's core (a sphere's centre, a capsule's
        segment) to every point: spheres ``(..., m, ks, 3)``, capsules ``(..., m, kc, 3)`` (only
        the non-empty kinds), unchecked."""
        out = []
        pe = p[..., :, None, :]  # (..., m, 1, 3)
        if self.n_spheres:
            out.append(pe - self.sphere_centers[..., None, :, :])  # (..., m, ks, 3)
        if self.n_capsules:
            ab = self._ab[..., None, :, :]  # (*B, 1, kc, 3)
            ap = pe - self.capsule_a[..., None, :, :]  # (..., m, kc, 3)
            t = np.einsum("...i,...i->...", ap, np.broadcast_to(ab, ap.shape)) * self._inv_L2[..., None, :]
            np.clip(t, 0.0, 1.0, out=t)
            ap -= t[..., None] * ab
            out.append(ap)
        return out

    def _parts(self, p: np.ndarray) -> list[np.ndarray]:
        """Signed distances to the spheres ``(..., m, ks)`` and to the capsules ``(..., m, kc)``
        (only the non-empty kinds), unchecked."""
        radii = [r for r in (self.sphere_radii, self.capsule_radii) if r.shape[0]]
        return [np.sqrt(np.einsum("...i,...i->...", v, v)) - r for v, r in zip(self._offsets(p), radii)]

    def _distances(self, p: np.ndarray) -> np.ndarray:
        """Unchecked :meth:`distances`."""
        parts = self._parts(p)
        if not parts:
            return np.full(p.shape[:-1] + (0,), np.inf)
        if len(parts) == 1:
            return parts[0]
        lead = np.broadcast_shapes(parts[0].shape[:-1], parts[1].shape[:-1])
        return np.concatenate([np.broadcast_to(x, lead + x.shape[-1:]) for x in parts], axis=-1)

    def _signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Unchecked :meth:`signed_distance`."""
        parts = self._parts(p)
        if not parts:
            return np.full(p.shape[:-1], np.inf)
        out = parts[0].min(axis=-1)
        for x in parts[1:]:
            out = np.minimum(out, x.min(axis=-1))
        return out


#: What the controllers take as ``obstacles``: None, a shape, a sequence of shapes, a set or a field.
ObstacleLike: TypeAlias = None | Sphere | Capsule | ObstacleSet | SDFObstacle | Sequence[Sphere | Capsule]


def as_obstacle_set(obstacles: ObstacleLike, name: str = "obstacles") -> ObstacleSet | SDFObstacle | None:
    """Coerce ``None``, a :class:`Sphere`, a :class:`Capsule`, a sequence of them, or an
    :class:`ObstacleSet` into an :class:`ObstacleSet` (``None`` when there is no obstacle); an
    :class:`SDFObstacle` is returned as it is."""
    if obstacles is None:
        return None
    if isinstance(obstacles, SDFObstacle):
        return obstacles
    if isinstance(obstacles, ObstacleSet):
        return None if obstacles.is_empty else obstacles
    if isinstance(obstacles, (Sphere, Capsule)):
        return ObstacleSet.from_shapes([obstacles])
    if isinstance(obstacles, (list, tuple)):
        if len(obstacles) == 0:
            return None
        try:
            return ObstacleSet.from_shapes(obstacles)
        except ValueError as exc:
            raise ValueError(f"{name}: {exc}") from None
    raise ValueError(
        f"{name} must be None, a Sphere, a Capsule, a list of them, an ObstacleSet or an SDFObstacle; "
        f"got {type(obstacles).__name__}"
    )
