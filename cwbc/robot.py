"""Robot description: segment geometry, actuation limits, TOML I/O, tendon mapping.

Actuation convention (see DESIGN.md): the actuation vector ``q`` has three
entries per segment, ``[dL, c1, c2]`` in metres.

* ``dL``  -- extension of the segment: its length is ``l = l0 + dL``.
* ``c1``, ``c2`` -- differential cable displacements that bend the segment.
  With cable offset ``d`` the (constant) body-frame curvature of the segment is
  ``uy = c1 / (l d)``, ``ux = -c2 / (l d)``, ``uz = 0``.  A positive ``c1``
  bends the segment toward its local +x axis, a positive ``c2`` toward +y.
  The total bending angle of a segment is ``sqrt(c1**2 + c2**2) / d``,
  independent of its extension.

Tendon space: each segment is driven by three tendons at angles
``phi_j = 0, 120, 240`` degrees about the local z axis, at radius ``d``.
The displacement of tendon ``j`` (change of its length along its own segment,
positive = the tendon is paid out, negative = pulled in) is, to first order in
the curvature,

    t_j = dL - (c1 cos(phi_j) + c2 sin(phi_j)),

and because the cosines and sines of the three angles sum to zero the map is
inverted exactly by

    dL = mean_j t_j,
    c1 = -(2/3) sum_j t_j cos(phi_j),
    c2 = -(2/3) sum_j t_j sin(phi_j).

The mapping is local to each segment: a tendon of a distal segment that is
routed through proximal segments also changes length with their bending; a
motor-level map must add those contributions for the robot at hand.

Shapes: ``nq = 3 * n_segments``; every array function accepts any leading
batch dimensions ``(..., nq)``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

import tomli_w

from ._checks import bounded, check_keys, check_range, validate_fields
from .io import read_text, write_text_atomic

__all__ = ["SegmentSpec", "PlantParams", "RobotSpec", "TENDON_ANGLES", "as_actuation"]

#: Angles of the three tendons of every segment about its local z axis (radians).
TENDON_ANGLES = np.array([0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0])

_SEGMENT_KEYS = {"l0", "d", "dl_limits", "c_limits"}
_ROBOT_KEYS = {"name", "segments", "plant"}


def _limits(value: object, field_name: str) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{field_name} must be a pair (lo, hi) of numbers in metres, got {value!r}")
    lo = check_range(value[0], f"{field_name}[0]")
    hi = check_range(value[1], f"{field_name}[1]")
    if not lo < hi:
        raise ValueError(f"{field_name} must satisfy lo < hi, got ({lo}, {hi})")
    return lo, hi


@dataclass(frozen=True)
class SegmentSpec:
    """One tendon-driven segment.

    Parameters
    ----------
    l0 : float
        Rest length in metres (> 0).
    d : float
        Cable offset from the backbone in metres (> 0).
    dl_limits : (float, float)
        Range of the extension ``dL`` in metres; ``l0 + lo`` must stay > 0.
    c_limits : (float, float)
        Range of each differential cable displacement ``c1`` and ``c2`` in metres.
    """

    l0: float
    d: float
    dl_limits: tuple[float, float] = (-0.03, 0.03)
    c_limits: tuple[float, float] = (-0.015, 0.015)

    def __post_init__(self) -> None:
        l0 = check_range(self.l0, "l0 (segment rest length)", 0.0, lo_open=True, unit="m")
        d = check_range(self.d, "d (cable offset)", 0.0, lo_open=True, unit="m")
        dl = _limits(self.dl_limits, "dl_limits")
        c = _limits(self.c_limits, "c_limits")
        if l0 + dl[0] <= 0:
            raise ValueError(
                f"dl_limits lower bound {dl[0]} makes the segment length l0 + dL <= 0 (l0 = {l0}); it must be > {-l0}"
            )
        object.__setattr__(self, "l0", l0)
        object.__setattr__(self, "d", d)
        object.__setattr__(self, "dl_limits", dl)
        object.__setattr__(self, "c_limits", c)

    @property
    def l_max(self) -> float:
        """Largest length the segment can reach (m)."""
        return self.l0 + self.dl_limits[1]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "segment") -> SegmentSpec:
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be a table with keys {sorted(_SEGMENT_KEYS)}, got {data!r}")
        check_keys(data, _SEGMENT_KEYS, where)
        missing = {"l0", "d"} - set(data)
        if missing:
            raise ValueError(f"{where}: missing required key(s) {sorted(missing)}")
        try:
            return cls(**dict(data))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "l0": self.l0,
            "d": self.d,
            "dl_limits": list(self.dl_limits),
            "c_limits": list(self.c_limits),
        }


def _vec3(value: object, field_name: str) -> tuple[float, float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{field_name} must be a list of 3 numbers, got {value!r}")
    return tuple(check_range(v, f"{field_name}[{i}]") for i, v in enumerate(value))  # type: ignore[return-value]


@dataclass(frozen=True)
class PlantParams:
    """Mechanical properties of the robot body, used by the Cosserat "real robot" plant
    (:mod:`cwbc.plant`); the kinematic model ignores them.  TOML table ``[plant]``.

    The body is modelled as an elastic rod of circular cross-section (radius
    ``rod_radius``) with Young's modulus ``youngs_modulus`` and shear modulus
    ``shear_modulus`` (Pa), so ``EI = E pi r^4 / 4``, ``GJ = G pi r^4 / 2``,
    ``EA = E pi r^2``, ``GA = G pi r^2``; its weight per unit length is
    ``density * pi r^2 * |gravity|`` (the effective density of the whole body: backbone,
    spacer disks, tendons).  ``gravity`` (m/s^2, world frame; the base is at the origin with z
    up) and a constant external ``tip_force`` (N) and ``tip_moment`` (N m) load it.
    ``tendon_coupling`` in [0, 1] scales how much the tendons of distal segments, routed
    through proximal ones, compress and bend them (0 disables it, 1 is frictionless
    straight routing with equal tensions).

    The defaults describe a soft polymer body of 17 mm diameter whose sag under its own
    weight moves the tip by a few millimetres when the robot is bent.
    """

    youngs_modulus: float = bounded(8.0e6, gt=0, unit="Pa")
    shear_modulus: float = bounded(2.76e6, gt=0, unit="Pa")  # Poisson ratio about 0.45
    rod_radius: float = bounded(0.0085, gt=0, unit="m")
    density: float = bounded(1100.0, gt=0, unit="kg/m^3")
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    tip_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tip_moment: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tendon_coupling: float = bounded(0.03, ge=0, le=1)

    def __post_init__(self) -> None:
        validate_fields(self, "plant.")
        for name in ("gravity", "tip_force", "tip_moment"):
            object.__setattr__(self, name, _vec3(getattr(self, name), f"plant.{name}"))

    @property
    def area(self) -> float:
        return math.pi * self.rod_radius**2

    @property
    def second_moment(self) -> float:
        return math.pi * self.rod_radius**4 / 4.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "youngs_modulus": self.youngs_modulus,
            "shear_modulus": self.shear_modulus,
            "rod_radius": self.rod_radius,
            "density": self.density,
            "gravity": list(self.gravity),
            "tip_force": list(self.tip_force),
            "tip_moment": list(self.tip_moment),
            "tendon_coupling": self.tendon_coupling,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "plant") -> PlantParams:
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be a table, got {data!r}")
        check_keys(data, cls.__dataclass_fields__, where)
        try:
            return cls(**dict(data))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class RobotSpec:
    """A multi-segment tendon-driven continuum robot (any number of segments).

    The base sits at the origin with z up; each segment starts at the end frame
    of the previous one.  ``nq = 3 * len(segments)``.
    """

    segments: tuple[SegmentSpec, ...]
    name: str = "robot"
    plant: PlantParams = field(default_factory=PlantParams)
    _q_min: np.ndarray = field(init=False, repr=False, compare=False)
    _q_max: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        segs = tuple(self.segments) if isinstance(self.segments, (list, tuple)) else None
        if not segs:
            raise ValueError("segments must be a non-empty sequence of SegmentSpec")
        for i, s in enumerate(segs):
            if not isinstance(s, SegmentSpec):
                raise ValueError(f"segments[{i}] must be a SegmentSpec, got {type(s).__name__}")
        if not isinstance(self.name, str):
            raise ValueError(f"name must be a string, got {self.name!r}")
        if not isinstance(self.plant, PlantParams):
            raise ValueError(f"plant must be a PlantParams, got {type(self.plant).__name__}")
        object.__setattr__(self, "segments", segs)
        lo = np.array([[s.dl_limits[0], s.c_limits[0], s.c_limits[0]] for s in segs]).ravel()
        hi = np.array([[s.dl_limits[1], s.c_limits[1], s.c_limits[1]] for s in segs]).ravel()
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "_q_min", lo)
        object.__setattr__(self, "_q_max", hi)

    # ------------------------------------------------------------------ basics
    @classmethod
    def default(cls) -> RobotSpec:
        """The robot of Kasaei et al. (2025): 3 segments, l0 = 0.05 m, d = 0.0075 m,
        dL in [-0.03, 0.03] m, c1, c2 in [-0.015, 0.015] m."""
        seg = SegmentSpec(l0=0.05, d=0.0075, dl_limits=(-0.03, 0.03), c_limits=(-0.015, 0.015))
        return cls(segments=(seg, seg, seg), name="kasaei2025-3seg")

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def nq(self) -> int:
        """Size of the actuation vector (3 per segment)."""
        return 3 * len(self.segments)

    @property
    def q_min(self) -> np.ndarray:
        """Lower actuation bounds, shape (nq,), read-only."""
        return self._q_min

    @property
    def q_max(self) -> np.ndarray:
        """Upper actuation bounds, shape (nq,), read-only."""
        return self._q_max

    @property
    def l0(self) -> np.ndarray:
        """Rest lengths, shape (n_segments,)."""
        return np.array([s.l0 for s in self.segments])

    @property
    def d(self) -> np.ndarray:
        """Cable offsets, shape (n_segments,)."""
        return np.array([s.d for s in self.segments])

    @property
    def rest_length(self) -> float:
        """Total length of the straight robot at q = 0 (m)."""
        return float(sum(s.l0 for s in self.segments))

    def q_labels(self) -> list[str]:
        """Names of the actuation entries: dL_1, c1_1, c2_1, dL_2, ..."""
        return [f"{n}_{i + 1}" for i in range(self.n_segments) for n in ("dL", "c1", "c2")]

    def zero(self) -> np.ndarray:
        """The straight, rest configuration q = 0, shape (nq,)."""
        return np.zeros(self.nq)

    # -------------------------------------------------------------- validation
    def validate_q(self, q: ArrayLike, name: str = "q") -> np.ndarray:
        """Return ``q`` as a float array of shape (..., nq) or raise ``ValueError``.

        Checks the last dimension and that every entry is finite; does not check
        the limits (see :meth:`check`).
        """
        return as_actuation(q, self.nq, name)

    def check(self, q: ArrayLike, name: str = "q", tol: float = 0.0) -> np.ndarray:
        """Validate ``q (..., nq)`` and raise ``ValueError`` if any entry is outside
        ``[q_min - tol, q_max + tol]``, naming the first offending entry and its range."""
        q = self.validate_q(q, name)
        low = q < self._q_min - tol
        high = q > self._q_max + tol
        bad = low | high
        if bad.any():
            idx = np.argwhere(bad)[0]
            j = int(idx[-1])
            where = f"{name}[{', '.join(str(int(i)) for i in idx)}]"
            raise ValueError(
                f"{where} ({self.q_labels()[j]}) = {q[tuple(idx)]:.6g} m is outside its limits "
                f"[{self._q_min[j]:.6g}, {self._q_max[j]:.6g}] m ({int(bad.sum())} of {q.size} entries out of range)"
            )
        return q

    def within_limits(self, q: ArrayLike) -> np.ndarray:
        """Boolean array (...,) telling which configurations are inside the limits."""
        q = self.validate_q(q)
        return np.all((q >= self._q_min) & (q <= self._q_max), axis=-1)

    def clip(self, q: ArrayLike, name: str = "q") -> np.ndarray:
        """Validate ``q (..., nq)`` (shape, finiteness) and clamp it into the limits."""
        q = self.validate_q(q, name)
        return np.clip(q, self._q_min, self._q_max)

    def lengths(self, q: ArrayLike) -> np.ndarray:
        """Segment lengths ``l0 + dL``, shape (..., n_segments)."""
        q = self.validate_q(q)
        return self.l0 + q[..., 0::3]

    def curvatures(self, q: ArrayLike) -> np.ndarray:
        """Body-frame curvature ``(ux, uy, 0)`` of each segment, shape (..., n_segments, 3), 1/m."""
        q = self.validate_q(q)
        l = self.l0 + q[..., 0::3]
        ld = l * self.d
        u = np.zeros(q.shape[:-1] + (self.n_segments, 3))
        u[..., 0] = -q[..., 2::3] / ld
        u[..., 1] = q[..., 1::3] / ld
        return u

    # ------------------------------------------------------------ tendon space
    def to_tendons(self, q: ArrayLike) -> np.ndarray:
        """Actuation ``q (..., nq)`` -> tendon displacements ``(..., n_segments, 3)`` in metres.

        ``t[..., i, j]`` is the length change of tendon ``j`` (at angle
        ``TENDON_ANGLES[j]``) of segment ``i`` along that segment; positive = paid out.
        """
        q = self.validate_q(q)
        qs = q.reshape(q.shape[:-1] + (self.n_segments, 3))
        dl, c1, c2 = qs[..., 0:1], qs[..., 1:2], qs[..., 2:3]
        return dl - (c1 * np.cos(TENDON_ANGLES) + c2 * np.sin(TENDON_ANGLES))

    def from_tendons(self, t: ArrayLike) -> np.ndarray:
        """Tendon displacements ``(..., n_segments, 3)`` -> actuation ``q (..., nq)``; exact inverse
        of :meth:`to_tendons`."""
        t = np.asarray(t, dtype=float)
        if t.ndim < 2 or t.shape[-2:] != (self.n_segments, 3):
            raise ValueError(f"tendon displacements must have shape (..., {self.n_segments}, 3), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("tendon displacements contain NaN or inf")
        dl = t.mean(axis=-1)
        c1 = -(2.0 / 3.0) * (t * np.cos(TENDON_ANGLES)).sum(axis=-1)
        c2 = -(2.0 / 3.0) * (t * np.sin(TENDON_ANGLES)).sum(axis=-1)
        return np.stack([dl, c1, c2], axis=-1).reshape(t.shape[:-2] + (self.nq,))

    # ---------------------------------------------------------------- TOML I/O
    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "segments": [s.to_dict() for s in self.segments], "plant": self.plant.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "robot description") -> RobotSpec:
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: expected a table, got {type(data).__name__}")
        check_keys(data, _ROBOT_KEYS, source, what="top-level keys")
        if "segments" not in data:
            raise ValueError(f"{source}: missing [[segments]] tables (one per segment)")
        raw = data["segments"]
        if not isinstance(raw, list) or not raw:
            raise ValueError(f"{source}: segments must be a non-empty array of tables ([[segments]])")
        segs = tuple(SegmentSpec.from_dict(s, where=f"{source}: segments[{i}]") for i, s in enumerate(raw))
        name = data.get("name", "robot")
        if not isinstance(name, str):
            raise ValueError(f"{source}: name must be a string, got {name!r}")
        plant = PlantParams.from_dict(data.get("plant", {}), where=f"{source}: [plant]")
        return cls(segments=segs, name=name, plant=plant)

    @classmethod
    def from_toml_string(cls, text: str, source: str = "<string>") -> RobotSpec:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{source}: malformed TOML: {exc}") from None
        return cls.from_dict(data, source=source)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> RobotSpec:
        """Load a robot description file (see ``robots/default.toml``)."""
        return cls.from_toml_string(read_text(path, "robot description"), source=str(path))

    def to_toml_string(self) -> str:
        """The description as TOML text (loads back with :meth:`from_toml_string` to an equal spec)."""
        lines = [
            "# cwbc robot description. Units: metres.",
            "# One [[segments]] table per segment, base first. Actuation per segment: [dL, c1, c2];",
            "# l = l0 + dL, curvature uy = c1 / (l d), ux = -c2 / (l d).",
            f"name = {tomli_w.dumps({'n': self.name})[4:].strip()}",
        ]
        for s in self.segments:
            lines += [
                "",
                "[[segments]]",
                f"l0 = {s.l0!r}",
                f"d = {s.d!r}",
                f"dl_limits = [{s.dl_limits[0]!r}, {s.dl_limits[1]!r}]",
                f"c_limits = [{s.c_limits[0]!r}, {s.c_limits[1]!r}]",
            ]
        p = self.plant
        lines += [
            "",
            "# Mechanical properties for the Cosserat plant (SI units: Pa, m, kg/m^3, m/s^2, N, N m).",
            "[plant]",
            f"youngs_modulus = {p.youngs_modulus!r}",
            f"shear_modulus = {p.shear_modulus!r}",
            f"rod_radius = {p.rod_radius!r}",
            f"density = {p.density!r}",
            f"gravity = [{', '.join(repr(v) for v in p.gravity)}]",
            f"tip_force = [{', '.join(repr(v) for v in p.tip_force)}]",
            f"tip_moment = [{', '.join(repr(v) for v in p.tip_moment)}]",
            f"tendon_coupling = {p.tendon_coupling!r}",
        ]
        return "\n".join(lines) + "\n"

    def to_toml(self, path: str | os.PathLike[str]) -> None:
        """Write the description atomically (a temporary file renamed into place)."""
        write_text_atomic(path, self.to_toml_string())


def as_actuation(q: ArrayLike, nq: int, name: str = "q") -> np.ndarray:
    """Convert ``q`` to a float64 array of shape (..., nq); raise ``ValueError`` naming ``name``
    when the last dimension is not ``nq`` or an entry is NaN/inf."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers with shape (..., {nq})") from None
    if arr.ndim == 0 or arr.shape[-1] != nq:
        raise ValueError(
            f"{name} must have shape (..., {nq}) (3 entries [dL, c1, c2] per segment), got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return arr
