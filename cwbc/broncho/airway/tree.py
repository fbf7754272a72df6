"""The bronchial tree: :class:`Branch`, :class:`Target` and :class:`Airway` (validated at
construction; route queries, the signed distance to the lumen wall, the wall as an obstacle, a
sampled grid of it) and its ``phantom.json`` form (:func:`save_phantom`, :func:`load_phantom`)."""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import bounded, validate_fields
from ...geometry import GridSDF, LazyGridSDF, SDFObstacle
from ...io import write_text_atomic
from .anatomy import DEFAULT_SCALE
from .sdf import GridFill, _cone_arrays, _frozen, _points, _union_sd

__all__ = ["Branch", "Target", "Airway", "save_phantom", "load_phantom"]

_JSON_FORMAT = "cwbc-phantom"

#: How many grids :meth:`Airway.sdf_grid` keeps for reuse (least recently used dropped first).
GRID_CACHE_SIZE = 4
_GRID_CACHE: OrderedDict[tuple[Any, ...], GridSDF] = OrderedDict()


_FRAME = "origin = trachea entrance (robot base); +z caudal into the lung, +x patient's left, +y anterior; metres"


@dataclass(frozen=True, eq=False)
class Branch:
    """One airway branch: a centreline ``points (n, 3)`` (metres, proximal first) with lumen
    radii ``radius (n,)`` (metres, > 0); ``parent`` is the name of the branch it leaves
    (``None`` for the trachea)."""

    name: str
    parent: str | None
    points: np.ndarray
    radius: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"branch name must be a non-empty string, got {self.name!r}")
        if self.parent is not None and (not isinstance(self.parent, str) or not self.parent):
            raise ValueError(f"branch {self.name!r}: parent must be a branch name or None, got {self.parent!r}")
        try:
            p = np.array(self.points, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"branch {self.name!r}: points must be numbers with shape (n, 3)") from None
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
            raise ValueError(f"branch {self.name!r}: points must have shape (n, 3) with n >= 2, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"branch {self.name!r}: points contain NaN or inf")
        try:
            r = np.array(self.radius, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"branch {self.name!r}: radius must be numbers with shape (n,)") from None
        if r.shape != (p.shape[0],):
            raise ValueError(
                f"branch {self.name!r}: radius must have shape ({p.shape[0]},) (one per point), got {r.shape}"
            )
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"branch {self.name!r}: radius must be finite and > 0 m, got {r.tolist()}")
        object.__setattr__(self, "points", _frozen(p))
        object.__setattr__(self, "radius", _frozen(r))

    @property
    def length(self) -> float:
        """Centreline length, metres."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from the first to the last centreline point."""
        d = self.points[-1] - self.points[0]
        unit: np.ndarray = d / np.linalg.norm(d)
        return unit

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "parent": self.parent,
            "points": self.points.tolist(),
            "radius": self.radius.tolist(),
        }


#: The trachea, the main bronchi, the bronchus intermedius and the lobar bronchi: where an
#: operator model is calibrated before the segmental targets (``--targets calibration``).
CALIBRATION_BRANCHES = ("trachea", "RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL")


@dataclass(frozen=True, eq=False)
class Target:
    """A named target region: ``point (3,)`` (metres) on the centreline of ``branch``."""

    name: str
    branch: str
    point: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"target name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.branch, str) or not self.branch:
            raise ValueError(f"target {self.name!r}: branch must be a branch name, got {self.branch!r}")
        try:
            p = np.array(self.point, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"target {self.name!r}: point must be 3 numbers (metres)") from None
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"target {self.name!r}: point must be 3 finite numbers (metres), got {self.point!r}")
        object.__setattr__(self, "point", _frozen(p))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "branch": self.branch, "point": self.point.tolist()}


class _Cones(TypedDict):
    """The round cones of an airway: ``all`` (:func:`~cwbc.broncho.airway.sdf._cone_arrays` of every
    centreline segment) and ``raw`` = end centres ``a``, ``b``, end radii ``r1``, ``r2`` and the
    index of the owning branch, one row per segment."""

    all: dict[str, np.ndarray]
    raw: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True, eq=False)
class Airway:
    """A bronchial tree: ``branches`` (the first is the root, the trachea), ``targets`` and the
    ``scale`` (phantom / human length ratio) it was built at.  Validated at construction:
    unique names, one root, every parent known, no cycles, every target on a known branch
    and inside the lumen."""

    branches: tuple[Branch, ...]
    targets: tuple[Target, ...] = ()
    scale: float = bounded(DEFAULT_SCALE, gt=0)
    _index: dict[str, int] = field(init=False, repr=False)
    _cones: _Cones = field(init=False, repr=False)

    def __post_init__(self) -> None:
        validate_fields(self)
        branches = tuple(self.branches)
        targets = tuple(self.targets)
        for i, b in enumerate(branches):
            if not isinstance(b, Branch):
                raise ValueError(f"branches[{i}] must be a Branch, got {type(b).__name__}")
        for i, t in enumerate(targets):
            if not isinstance(t, Target):
                raise ValueError(f"targets[{i}] must be a Target, got {type(t).__name__}")
        if not branches:
            raise ValueError("an airway needs at least one branch (the trachea)")
        index: dict[str, int] = {}
        for i, b in enumerate(branches):
            if b.name in index:
                raise ValueError(f"branch name {b.name!r} appears twice (branches[{index[b.name]}] and [{i}])")
            index[b.name] = i
        roots = [b.name for b in branches if b.parent is None]
        if len(roots) != 1:
            raise ValueError(f"an airway needs exactly one root branch (parent null), got {roots}")
        for b in branches:
            if b.parent is not None and b.parent not in index:
                raise ValueError(f"branch {b.name!r}: parent {b.parent!r} is not a branch of this airway")
        for b in branches:  # cycles
            seen = {b.name}
            cur = b
            while cur.parent is not None:
                if cur.parent in seen:
                    raise ValueError(f"branch {b.name!r}: its parent chain loops back to {cur.parent!r}")
                seen.add(cur.parent)
                cur = branches[index[cur.parent]]
        names: set[str] = set()
        for t in targets:
            if t.name in names:
                raise ValueError(f"target name {t.name!r} appears twice")
            names.add(t.name)
            if t.branch not in index:
                raise ValueError(f"target {t.name!r}: branch {t.branch!r} is not a branch of this airway")
        object.__setattr__(self, "branches", branches)
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "_index", index)
        a = np.concatenate([b.points[:-1] for b in branches])
        bb = np.concatenate([b.points[1:] for b in branches])
        r1 = np.concatenate([b.radius[:-1] for b in branches])
        r2 = np.concatenate([b.radius[1:] for b in branches])
        owner = np.concatenate([np.full(len(b.radius) - 1, i) for i, b in enumerate(branches)])
        cones: _Cones = {"all": _cone_arrays(a, bb, r1, r2), "raw": (a, bb, r1, r2, owner)}
        object.__setattr__(self, "_cones", cones)
        if targets:
            d = self.signed_distance(np.stack([t.point for t in targets]))
            bad = [f"{t.name} ({di:.4g} m)" for t, di in zip(targets, d) if not di > 0]
            if bad:
                raise ValueError(f"targets outside the lumen (signed distance to the wall <= 0): {', '.join(bad)}")

    # ------------------------------------------------------------------- queries
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.branches)

    @property
    def root(self) -> Branch:
        return next(b for b in self.branches if b.parent is None)

    def branch(self, name: str) -> Branch:
        """The branch called ``name``."""
        try:
            return self.branches[self._index[name]]
        except KeyError:
            raise ValueError(f"no branch named {name!r}; branches: {', '.join(self.names)}") from None

    def target(self, name: str) -> Target:
        """The target called ``name``; a branch name that is no target's name gives the branch's
        own target (:meth:`branch_target`), for the trachea, main and lobar bronchi
        (:data:`CALIBRATION_BRANCHES`) on which an operator model is calibrated."""
        for t in self.targets:
            if t.name == name:
                return t
        if name in self._index:
            return self.branch_target(name)
        raise ValueError(f"no target or branch named {name!r}; targets: {', '.join(t.name for t in self.targets)}")

    def branch_target(self, name: str, fraction: float = 0.75) -> Target:
        """A target on branch ``name``'s centreline at ``fraction`` of its length from its start
        (0.75: inside the branch, short of the bifurcation where the tip could as well be in a
        child), named after the branch."""
        f = float(fraction)
        if not (math.isfinite(f) and 0.0 <= f <= 1.0):
            raise ValueError(f"fraction must be a number in [0, 1], got {fraction!r}")
        b = self.branch(name)
        seg = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        point = np.array([np.interp(f * s[-1], s, b.points[:, k]) for k in range(3)])
        return Target(name, name, point)

    def children(self, name: str) -> tuple[Branch, ...]:
        self.branch(name)
        return tuple(b for b in self.branches if b.parent == name)

    def path_to(self, name: str) -> list[str]:
        """Branch names from the root (trachea) to ``name`` (a branch or a target name)."""
        if name not in self._index and any(t.name == name for t in self.targets):
            name = self.target(name).branch
        cur = self.branch(name)
        out = [cur.name]
        while cur.parent is not None:
            cur = self.branch(cur.parent)
            out.append(cur.name)
        return out[::-1]

    def generation(self, name: str) -> int:
        """Number of branchings between the trachea (0) and ``name``."""
        return len(self.path_to(name)) - 1

    def route_centerline(self, target: str) -> np.ndarray:
        """Centreline points ``(n, 3)`` from the trachea entrance to a target's point (metres)."""
        t = self.target(target)
        pts = [self.branch(n).points for n in self.path_to(t.branch)]
        out = [pts[0]] + [p[1:] if np.allclose(p[0], q[-1]) else p for q, p in zip(pts[:-1], pts[1:])]
        line = np.concatenate(out)
        return np.concatenate([line, t.point[None]]) if not np.allclose(line[-1], t.point) else line

    # ----------------------------------------------------------- signed distance
    def _subset(self, branches: Iterable[str] | None) -> Mapping[str, np.ndarray]:
        if branches is None:
            return self._cones["all"]
        names = list(branches)
        if not names:
            raise ValueError("branches must name at least one branch (or be None for all)")
        idx = np.array([self._index[n] if n in self._index else -1 for n in names])
        if np.any(idx < 0):
            unknown = [n for n, i in zip(names, idx) if i < 0]
            raise ValueError(f"unknown branch names {unknown}; branches: {', '.join(self.names)}")
        a, b, r1, r2, owner = self._cones["raw"]
        m = np.isin(owner, idx)
        return _cone_arrays(a[m], b[m], r1[m], r2[m])

    def signed_distance(self, points: ArrayLike, branches: Iterable[str] | None = None) -> np.ndarray:
        """Distance to the lumen wall, **positive inside the lumen** (metres), ``(..., 3) -> (...)``.

        ``branches`` restricts the lumen to those branches (the others become tissue: a
        conservative, faster wall for work near one route).
        """
        p = _points(points)
        c = self._subset(branches)
        return -_union_sd(p.reshape(-1, 3), c).reshape(p.shape[:-1])

    def wall_obstacle(self, branches: Iterable[str] | None = None, name: str = "airway wall") -> SDFObstacle:
        """The lumen wall as a :class:`cwbc.geometry.SDFObstacle` (positive = inside the lumen =
        free space); ``branches`` as in :meth:`signed_distance` (decided here, once)."""
        c = self._subset(branches)

        def fn(p: np.ndarray) -> np.ndarray:
            p = np.asarray(p, dtype=float)
            return -_union_sd(p.reshape(-1, 3), c).reshape(p.shape[:-1])

        return SDFObstacle(fn, name=name)

    def sdf_grid(
        self, branches: Iterable[str] | None = None, spacing: float = 0.0015, margin: float = 0.01, lazy: bool = True
    ) -> GridSDF:
        """The signed distance of :meth:`signed_distance` (``branches`` as there) sampled on a
        regular grid over the lumen's bounding box plus ``margin``, for fast trilinear lookups
        (:class:`cwbc.geometry.GridSDF`).

        With ``lazy`` (the default) the grid is a :class:`cwbc.geometry.LazyGridSDF`: its nodes
        are computed in chunks when a lookup first needs them, bit for bit the values of the
        full grid (:class:`~cwbc.broncho.airway.sdf.GridFill`).  One route's grid has 3-9
        million nodes at the default 1.5 mm (3-8 s to compute whole on one core), mostly
        tissue that a trial never looks at.  Grids are kept for reuse (the last
        :data:`GRID_CACHE_SIZE`), keyed by the airway's content (its round cones and branch
        names, not the object or a seed: a transformed airway is another grid), the branches,
        spacing, margin and ``lazy``; the same arguments return the same object."""
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing must be a finite number > 0 m, got {spacing!r}")
        m = float(margin)
        if not (math.isfinite(m) and m >= 0):
            raise ValueError(f"margin must be a finite number >= 0 m, got {margin!r}")
        names = self.names if branches is None else list(branches)
        key = (self._content_digest(), None if branches is None else tuple(names), h, m, bool(lazy))
        grid = _GRID_CACHE.get(key)
        if grid is not None:
            _GRID_CACHE.move_to_end(key)
            return grid
        sub = [self.branch(n) for n in names]
        lo = np.min([(b.points - b.radius[:, None]).min(0) for b in sub], axis=0) - m
        hi = np.max([(b.points + b.radius[:, None]).max(0) for b in sub], axis=0) + m
        n = np.ceil((hi - lo) / h).astype(int) + 1
        axes = [lo[k] + h * np.arange(n[k]) for k in range(3)]
        if lazy:
            fill = GridFill((axes[0], axes[1], axes[2]), self._subset(branches), negate=True)
            grid = LazyGridSDF(lo, h, (int(n[0]), int(n[1]), int(n[2])), fill)
        else:
            P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            # the union's distance is 1-Lipschitz (a signed distance): GridSDF.clear_radius uses it
            grid = GridSDF(lo, h, self.signed_distance(P, branches=branches).reshape(tuple(n)), source_lipschitz=1.0)
        _GRID_CACHE[key] = grid
        while len(_GRID_CACHE) > GRID_CACHE_SIZE:
            _GRID_CACHE.popitem(last=False)
        return grid

    def _content_digest(self) -> str:
        """A digest of what the signed distance depends on: the round cones and branch names."""
        d = hashlib.sha256()
        for arr in self._cones["raw"]:
            d.update(np.ascontiguousarray(arr).tobytes())
        d.update("\0".join(self.names).encode())
        return d.hexdigest()

    def centerline_points(self) -> np.ndarray:
        """Every branch's centreline points, branch after branch ``(n, 3)`` (metres; a child's
        first point repeats its parent's last)."""
        return np.concatenate([b.points for b in self.branches])

    def transformed(self, rotation: ArrayLike, translation: ArrayLike) -> Airway:
        """This airway moved rigidly: every centreline point and target point ``p`` becomes
        ``rotation @ p + translation``; the radii, the names and the tree stay.  rotation : (3, 3)
        a proper rotation (orthonormal, determinant +1, to 1e-9); translation : (3,) metres.
        (A misregistered CT roadmap, :func:`~cwbc.broncho.airway.registration.misregister`, is
        one.)  Its signed distance at ``R p + t`` is this airway's at ``p``."""
        try:
            R = np.array(rotation, dtype=float)
            t = np.array(translation, dtype=float)
        except (TypeError, ValueError):
            raise ValueError("rotation must be a (3, 3) matrix and translation 3 numbers (metres)") from None
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"rotation must be a finite (3, 3) matrix, got shape {R.shape}")
        if not (np.allclose(R.T @ R, np.eye(3), atol=1e-9) and abs(np.linalg.det(R) - 1.0) < 1e-9):
            raise ValueError("rotation must be a proper rotation matrix (R^T R = I, det R = +1, to 1e-9)")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"translation must be 3 finite numbers (metres), got {translation!r}")
        branches = tuple(Branch(b.name, b.parent, b.points @ R.T + t, b.radius) for b in self.branches)
        targets = tuple(Target(g.name, g.branch, R @ g.point + t) for g in self.targets)
        return Airway(branches, targets, self.scale)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box ``(lo (3,), hi (3,))`` holding the whole lumen (metres)."""
        lo = np.min([(b.points - b.radius[:, None]).min(0) for b in self.branches], axis=0)
        hi = np.max([(b.points + b.radius[:, None]).max(0) for b in self.branches], axis=0)
        return lo, hi

    # ------------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": _JSON_FORMAT,
            "version": 1,
            "frame": _FRAME,
            "scale": self.scale,
            "branches": [b.to_dict() for b in self.branches],
            "targets": [t.to_dict() for t in self.targets],
        }

    @classmethod
    def from_dict(cls, data: object, source: str = "phantom") -> Airway:
        """Validate and build from the ``phantom.json`` structure; errors name the bad field."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: the top level must be an object with branches, targets, scale")
        missing = [k for k in ("branches", "targets", "scale") if k not in data]
        if missing:
            raise ValueError(f"{source}: missing key(s) {missing} (need branches, targets, scale)")
        known = {"branches", "targets", "scale", "format", "version", "frame", "seed", "config"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; allowed: {sorted(known)}")
        if "format" in data and data["format"] != _JSON_FORMAT:
            raise ValueError(f"{source}: format must be {_JSON_FORMAT!r}, got {data['format']!r}")
        scale = data["scale"]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
            raise ValueError(f"{source}: scale must be a number > 0, got {scale!r}")
        if not isinstance(data["branches"], list):
            raise ValueError(f"{source}: branches must be a list of objects")
        if not isinstance(data["targets"], list):
            raise ValueError(f"{source}: targets must be a list of objects")
        branches = []
        for i, b in enumerate(data["branches"]):
            where = f"{source}: branches[{i}]"
            if not isinstance(b, Mapping):
                raise ValueError(f"{where} must be an object with name, parent, points, radius")
            miss = [k for k in ("name", "parent", "points", "radius") if k not in b]
            if miss:
                raise ValueError(f"{where}: missing key(s) {miss}")
            extra = sorted(set(b) - {"name", "parent", "points", "radius"})
            if extra:
                raise ValueError(f"{where}: unknown key(s) {extra}")
            try:
                branches.append(Branch(b["name"], b["parent"], b["points"], b["radius"]))
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        targets = []
        for i, t in enumerate(data["targets"]):
            where = f"{source}: targets[{i}]"
            if not isinstance(t, Mapping):
                raise ValueError(f"{where} must be an object with name, branch, point")
            miss = [k for k in ("name", "branch", "point") if k not in t]
            if miss:
                raise ValueError(f"{where}: missing key(s) {miss}")
            try:
                targets.append(Target(t["name"], t["branch"], t["point"]))
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        try:
            return cls(tuple(branches), tuple(targets), float(scale))
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``phantom.json`` atomically; returns the path."""
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def save_phantom(airway: Airway, path: str | os.PathLike[str]) -> Path:
    """Write ``airway`` as JSON (atomically)."""
    return airway.save(path)


def load_phantom(path: str | os.PathLike[str]) -> Airway:
    """Read and validate a ``phantom.json``; a bad file raises ValueError naming what is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    return Airway.from_dict(data, source=str(path))
