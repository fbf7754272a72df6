"""Obstacle geometry for the controllers: spheres, capsules and vectorized obstacle sets.

A *signed distance* is measured from a point to an obstacle's **surface**: positive
outside, zero on the surface, negative inside (metres).  The distance to a set is the
minimum over its obstacles.

Obstacles may move.  An :class:`ObstacleSet` stores its positions with a *batch
shape* ``B`` in front of the obstacle axis: sphere centres ``(*B, ks, 3)``, capsule end
points ``(*B, kc, 3)``; radii are per obstacle, ``(ks,)`` and ``(kc,)``.  ``B = ()``
is a static set; ``B = (T,)`` gives one position per step of a horizon of length T.
Points passed to :meth:`ObstacleSet.signed_distance` have shape ``(..., *B, m, 3)``
(their leading dimensions must broadcast against ``B``), e.g. ``(K, T, m, 3)``
backbones of K sampled rollouts against a set with ``B = (T,)``.  Everything is one
vectorized numpy expression: no Python loop over points, samples or time steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence, Union

import numpy as np

__all__ = ["Sphere", "Capsule", "ObstacleSet", "SDFObstacle", "as_obstacle_set", "point_segment_distance"]


def _vec3(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (x, y, z) in metres, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (x, y, z in metres), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _radius(value: Any, name: str) -> float:
    try:
        r = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of metres, got {value!r}") from None
    if not math.isfinite(r):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if r < 0:
        raise ValueError(f"{name} must be >= 0 m, got {r}")
    return r


@dataclass(frozen=True)
class Sphere:
    """A static sphere: ``center`` (3,) and ``radius`` (>= 0), metres."""

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3(self.center, "Sphere.center"))
        object.__setattr__(self, "radius", _radius(self.radius, "Sphere.radius"))

    def signed_distance(self, points: Any) -> np.ndarray:
        """Signed distance from points ``(..., 3)`` to the surface, shape ``(...,)``."""
        p = _check_points(points, "points", min_ndim=1)
        return np.linalg.norm(p - self.center, axis=-1) - self.radius


@dataclass(frozen=True)
class Capsule:
    """A static capsule: the set of points within ``radius`` of the segment ``a``-``b``.

    ``a == b`` is allowed (a sphere).  Metres.
    """

    a: np.ndarray
    b: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _vec3(self.a, "Capsule.a"))
        object.__setattr__(self, "b", _vec3(self.b, "Capsule.b"))
        object.__setattr__(self, "radius", _radius(self.radius, "Capsule.radius"))

    def signed_distance(self, points: Any) -> np.ndarray:
        """Signed distance from points ``(..., 3)`` to the surface, shape ``(...,)``."""
        p = _check_points(points, "points", min_ndim=1)
        return point_segment_distance(p, self.a, self.b) - self.radius


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance from points ``p (..., 3)`` to segments ``a``-``b`` (broadcast, ``(..., 3)``).

    Degenerate segments (``a == b``) give the distance to the point ``a``.
    """
    ab = b - a
    ap = p - a
    L2 = np.einsum("...i,...i->...", ab, ab)
    inv = np.divide(1.0, L2, out=np.zeros_like(L2), where=L2 > 0)
    t = np.clip(np.einsum("...i,...i->...", ap, ab) * inv, 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1)


def _check_points(points: Any, name: str, min_ndim: int = 2) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers with shape (..., 3)") from None
    if p.ndim < min_ndim or p.shape[-1] != 3:
        want = "(..., m, 3)" if min_ndim >= 2 else "(..., 3)"
        raise ValueError(f"{name} must have shape {want} (metres), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or inf")
    return p


def _positions(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers with shape (*B, k, 3)") from None
    if arr.ndim < 2 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (*B, k, 3) (metres; B = () or (T,)), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _radii(value: Any, k: int, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {k} numbers (metres)") from None
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise ValueError(f"{name} must have shape ({k},) (one radius per obstacle), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0 m, got {arr.tolist()}")
    return arr


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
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
    gives ``+inf`` distances.
    """

    sphere_centers: np.ndarray | None = None
    sphere_radii: Any = None
    capsule_a: np.ndarray | None = None
    capsule_b: np.ndarray | None = None
    capsule_radii: Any = None
    batch_shape: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        # spheres
        if self.sphere_centers is None:
            if self.sphere_radii is not None and np.size(self.sphere_radii) > 0:
                raise ValueError("sphere_radii given without sphere_centers")
            sc = np.zeros((0, 3))
            sr = np.zeros(0)
        else:
            sc = _positions(self.sphere_centers, "sphere_centers")
            if self.sphere_radii is None:
                raise ValueError("sphere_radii is required with sphere_centers (one radius per sphere, metres)")
            sr = _radii(self.sphere_radii, sc.shape[-2], "sphere_radii")
        # capsules
        if self.capsule_a is None and self.capsule_b is None:
            if self.capsule_radii is not None and np.size(self.capsule_radii) > 0:
                raise ValueError("capsule_radii given without capsule_a / capsule_b")
            ca = cb = np.zeros((0, 3))
            cr = np.zeros(0)
        else:
            if self.capsule_a is None or self.capsule_b is None:
                raise ValueError("capsules need both capsule_a and capsule_b (end points, shape (*B, kc, 3))")
            ca = _positions(self.capsule_a, "capsule_a")
            cb = _positions(self.capsule_b, "capsule_b")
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
            if self.capsule_radii is None:
                raise ValueError("capsule_radii is required with capsules (one radius per capsule, metres)")
            cr = _radii(self.capsule_radii, ca.shape[-2], "capsule_radii")
        try:
            batch = np.broadcast_shapes(sc.shape[:-2], ca.shape[:-2])
        except ValueError:
            raise ValueError(
                f"sphere batch shape {sc.shape[:-2]} and capsule batch shape {ca.shape[:-2]} do not broadcast"
            ) from None
        object.__setattr__(self, "sphere_centers", _frozen(sc))
        object.__setattr__(self, "sphere_radii", _frozen(sr))
        object.__setattr__(self, "capsule_a", _frozen(ca))
        object.__setattr__(self, "capsule_b", _frozen(cb))
        object.__setattr__(self, "capsule_radii", _frozen(cr))
        object.__setattr__(self, "batch_shape", tuple(int(b) for b in batch))
        ab = cb - ca
        L2 = np.einsum("...i,...i->...", ab, ab)
        object.__setattr__(self, "_ab", _frozen(ab))
        object.__setattr__(self, "_inv_L2", _frozen(np.divide(1.0, L2, out=np.zeros_like(L2), where=L2 > 0)))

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

    def __repr__(self) -> str:
        return (
            f"ObstacleSet(n_spheres={self.n_spheres}, n_capsules={self.n_capsules}, "
            f"batch_shape={self.batch_shape})"
        )

    # ---------------------------------------------------------- constructors
    @classmethod
    def empty(cls) -> "ObstacleSet":
        return cls()

    @classmethod
    def from_shapes(cls, shapes: Iterable[Union[Sphere, Capsule]]) -> "ObstacleSet":
        """A static set (``batch_shape == ()``) from :class:`Sphere` / :class:`Capsule` objects."""
        spheres, capsules = [], []
        for i, s in enumerate(shapes):
            if isinstance(s, Sphere):
                spheres.append(s)
            elif isinstance(s, Capsule):
                capsules.append(s)
            else:
                raise ValueError(f"obstacles[{i}] must be a Sphere or a Capsule, got {type(s).__name__}")
        kw: dict[str, Any] = {}
        if spheres:
            kw["sphere_centers"] = np.stack([s.center for s in spheres])
            kw["sphere_radii"] = np.array([s.radius for s in spheres])
        if capsules:
            kw["capsule_a"] = np.stack([c.a for c in capsules])
            kw["capsule_b"] = np.stack([c.b for c in capsules])
            kw["capsule_radii"] = np.array([c.radius for c in capsules])
        return cls(**kw)

    @classmethod
    def moving_spheres(cls, centers: Any, radii: Any) -> "ObstacleSet":
        """Spheres with centres ``(*B, ks, 3)`` (e.g. ``(T, ks, 3)`` over a horizon), radii ``(ks,)``."""
        return cls(sphere_centers=centers, sphere_radii=radii)

    # -------------------------------------------------------------- slicing
    def at(self, index: int) -> "ObstacleSet":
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

        kw: dict[str, Any] = {}
        if self.n_spheres:
            kw.update(sphere_centers=take(self.sphere_centers), sphere_radii=self.sphere_radii)
        if self.n_capsules:
            kw.update(capsule_a=take(self.capsule_a), capsule_b=take(self.capsule_b), capsule_radii=self.capsule_radii)
        return ObstacleSet(**kw)

    # ------------------------------------------------------------- distances
    def distances(self, points: Any) -> np.ndarray:
        """Signed distance of every point to every obstacle.

        points: ``(..., m, 3)`` whose leading dimensions broadcast against :attr:`batch_shape`.
        Returns ``(..., m, ks + kc)``: spheres first, then capsules.
        """
        p = _check_points(points, "points")
        self._check_batch(p)
        return self._distances(p)

    def signed_distance(self, points: Any) -> np.ndarray:
        """Signed distance of every point to the set (minimum over obstacles), shape ``(..., m)``.

        points: ``(..., m, 3)`` whose leading dimensions broadcast against :attr:`batch_shape`.
        ``+inf`` for an empty set.
        """
        p = _check_points(points, "points")
        self._check_batch(p)
        return self._signed_distance(p)

    def min_distance(self, points: Any) -> np.ndarray:
        """Smallest signed distance over the points, shape ``(...)`` for points ``(..., m, 3)``."""
        return self.signed_distance(points).min(axis=-1)

    def min_over_points(self, points: Any) -> np.ndarray:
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
                d2 *= -2.0
                d2 += pp
                dj = d2.min(axis=-1)
                dj += cc[..., j]
                np.maximum(dj, 0.0, out=dj)
                np.sqrt(dj, out=dj)
                dj -= self.sphere_radii[j]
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
        out = None
        for j in range(self.n_capsules):  # obstacles are few; points and samples vectorized
            a = self.capsule_a[..., j, None, :]  # (*B, 1, 3)
            ab = self._ab[..., j, None, :]
            ap = p - a  # (..., m, 3)
            t = np.einsum("...i,...i->...", ap, np.broadcast_to(ab, ap.shape)) * self._inv_L2[..., j, None]
            np.clip(t, 0.0, 1.0, out=t)
            ap -= t[..., None] * ab
            d = np.sqrt(np.einsum("...i,...i->...", ap, ap).min(axis=-1)) - self.capsule_radii[j]
            out = d if out is None else np.minimum(out, d)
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

    def _parts(self, p: np.ndarray) -> list[np.ndarray]:
        """Signed distances to the spheres ``(..., m, ks)`` and to the capsules ``(..., m, kc)``
        (only the non-empty kinds), unchecked."""
        parts = []
        pe = p[..., :, None, :]  # (..., m, 1, 3)
        if self.n_spheres:
            diff = pe - self.sphere_centers[..., None, :, :]  # (..., m, ks, 3)
            parts.append(np.sqrt(np.einsum("...i,...i->...", diff, diff)) - self.sphere_radii)
        if self.n_capsules:
            ab = self._ab[..., None, :, :]  # (*B, 1, kc, 3)
            ap = pe - self.capsule_a[..., None, :, :]  # (..., m, kc, 3)
            t = np.einsum("...i,...i->...", ap, np.broadcast_to(ab, ap.shape)) * self._inv_L2[..., None, :]
            np.clip(t, 0.0, 1.0, out=t)
            ap -= t[..., None] * ab
            parts.append(np.sqrt(np.einsum("...i,...i->...", ap, ap)) - self.capsule_radii)
        return parts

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


class SDFObstacle:
    """A static obstacle given by any vectorized signed-distance function.

    ``fn(points (..., 3)) -> (...)`` returns the signed distance of each point to the obstacle
    surface in metres: positive in free space, negative inside the obstacle.  An airway wall,
    for instance, is "everything outside the lumen": ``fn = lumen radius - distance to the
    centreline``.  ``fn`` must be vectorized over any leading dimensions (it is called once on
    all K T predicted points); it should return finite values.

    Usable wherever an :class:`ObstacleSet` is (the controller's ``obstacles`` argument), with
    ``batch_shape == ()``.
    """

    batch_shape: tuple[int, ...] = ()
    is_empty = False

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], name: str = "sdf") -> None:
        if not callable(fn):
            raise ValueError(f"fn must be a callable points (..., 3) -> signed distance (...), got {fn!r}")
        self.fn = fn
        self.name = str(name)

    def __repr__(self) -> str:
        return f"SDFObstacle(name={self.name!r})"

    def signed_distance(self, points: Any) -> np.ndarray:
        """Signed distance of every point, ``(..., m, 3)`` -> ``(..., m)``."""
        p = _check_points(points, "points")
        d = self._signed_distance(p)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"{self.name}: the signed-distance function returned NaN or inf")
        return d

    def min_distance(self, points: Any) -> np.ndarray:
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


ObstacleLike = Union[None, Sphere, Capsule, ObstacleSet, SDFObstacle, Sequence[Union[Sphere, Capsule]]]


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
