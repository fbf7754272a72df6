"""Tip references: the paper's five trajectories with randomized parameters, and CSV files.

Used by the simulation scenarios (:mod:`cwbc.sim`), the hardware host (:mod:`cwbc.hardware`) and
tele-operation (:mod:`cwbc.teleop`); it depends only on :mod:`cwbc.model` and :mod:`cwbc.robot`.

The five tracking references of Kasaei et al. (2025), positions in metres, time ``t`` in s:

=============  ============================================================================
circle         ``(r cos wt, r sin wt, 0.13)``
curvy-edge     ``(r cos wt, r sin wt + eps cos 3wt, 0.13 + c |sin 2wt|)``
ellipse        ``(a cos wt, b sin wt, 0.13 + c sin 0.5wt)``
butterfly      ``(a sin(2 pi t/T), b cos(pi t/T), 0.1 + c sin(2 pi t/T))``
helix          ``(r sin wt, r cos wt, z0 - alpha t)``
=============  ============================================================================

Randomized parameters (as the paper): ``a, b, r ~ U[0.02, 0.07]`` m and ``c ~ U[0.01, 0.02]`` m.
The paper gives no range for the curvy-edge ripple ``eps``; we draw it from the ``c`` range,
``U[0.01, 0.02]`` m.

Timing (the paper states none; our choice, fixed so the speed does not depend on the run
length).  Every tracking reference runs :data:`DEFAULT_DURATION` = 10 s and traces its whole
closed curve exactly once in that time:

* circle, curvy-edge: ``w = 2 pi / 10 s`` (one lap);
* ellipse: ``w = 2 pi / 5 s`` (two laps, so the ``sin(0.5 wt)`` height term completes one cycle);
* butterfly: ``T = 5 s`` (``x`` has period 5 s and ``y`` 10 s: one closed figure in 10 s);
* helix: ``w = 2 pi / 5 s`` (two turns), ``z0 = 0.14`` m, ``alpha = 0.004`` m/s (descends 4 cm).

Peak tip speeds are below 0.1 m/s.  A longer ``duration`` keeps the same speed and repeats the
curve; a shorter one truncates it.  Every run starts from the straight robot (``q = 0``, tip at
``(0, 0, l_total)``), so the first seconds are an approach to the curve; the metrics include it.

Beyond its duration a reference holds its last point (so a controller's horizon near the end
of a run sees the reference stop there).

A user reference comes from a CSV file with the header ``t,x,y,z`` (seconds, metres), see
:func:`load_csv_reference`; it is linearly interpolated to the control period.

Reachability: :func:`check_reachability` solves a bound-constrained least-squares inverse
kinematics problem for every sampled reference point (a batched, projected Levenberg-Marquardt
from several starts, more starts and ``scipy.optimize.least_squares`` with bounds on any point
still off)
and reports the points the robot cannot reach within its actuation limits, with the distance.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from ._checks import check_number, check_range
from .io import read_text
from .model import jacobian, tip
from .robot import RobotSpec

__all__ = [
    "TRACKING_KINDS",
    "DEFAULT_DURATION",
    "PARAM_RANGES",
    "TIMING",
    "Reference",
    "AnalyticReference",
    "SampledReference",
    "make_reference",
    "sample_params",
    "load_csv_reference",
    "ReachabilityReport",
    "check_reachability",
]

#: Names of the five analytic tracking references.
TRACKING_KINDS = ("circle", "curvy-edge", "ellipse", "butterfly", "helix")

#: Default run length of every tracking reference (s).
DEFAULT_DURATION = 10.0

#: Ranges the random parameters are drawn from (m), per reference kind.
PARAM_RANGES: Mapping[str, Mapping[str, tuple[float, float]]] = MappingProxyType(
    {
        "circle": {"r": (0.02, 0.07)},
        "curvy-edge": {"r": (0.02, 0.07), "eps": (0.01, 0.02), "c": (0.01, 0.02)},
        "ellipse": {"a": (0.02, 0.07), "b": (0.02, 0.07), "c": (0.01, 0.02)},
        "butterfly": {"a": (0.02, 0.07), "b": (0.02, 0.07), "c": (0.01, 0.02)},
        "helix": {"r": (0.02, 0.07)},
    }
)

#: Fixed timing / offset constants per kind (s, rad/s, m, m/s); see the module docstring.
TIMING: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "circle": {"w": 2 * math.pi / 10.0, "z": 0.13},
        "curvy-edge": {"w": 2 * math.pi / 10.0, "z": 0.13},
        "ellipse": {"w": 2 * math.pi / 5.0, "z": 0.13},
        "butterfly": {"T": 5.0, "z": 0.10},
        "helix": {"w": 2 * math.pi / 5.0, "z0": 0.14, "alpha": 0.004},
    }
)


def _circle(t: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    wt = p["w"] * t
    return np.stack([p["r"] * np.cos(wt), p["r"] * np.sin(wt), np.full_like(t, p["z"])], axis=-1)


def _curvy_edge(t: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    wt = p["w"] * t
    return np.stack(
        [
            p["r"] * np.cos(wt),
            p["r"] * np.sin(wt) + p["eps"] * np.cos(3 * wt),
            p["z"] + p["c"] * np.abs(np.sin(2 * wt)),
        ],
        axis=-1,
    )


def _ellipse(t: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    wt = p["w"] * t
    return np.stack([p["a"] * np.cos(wt), p["b"] * np.sin(wt), p["z"] + p["c"] * np.sin(0.5 * wt)], axis=-1)


def _butterfly(t: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    ph = 2 * math.pi * t / p["T"]
    return np.stack([p["a"] * np.sin(ph), p["b"] * np.cos(0.5 * ph), p["z"] + p["c"] * np.sin(ph)], axis=-1)


def _helix(t: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    wt = p["w"] * t
    return np.stack([p["r"] * np.sin(wt), p["r"] * np.cos(wt), p["z0"] - p["alpha"] * t], axis=-1)


_FORMULAS: Mapping[str, Callable[[np.ndarray, Mapping[str, float]], np.ndarray]] = MappingProxyType(
    {
        "circle": _circle,
        "curvy-edge": _curvy_edge,
        "ellipse": _ellipse,
        "butterfly": _butterfly,
        "helix": _helix,
    }
)


class Reference:
    """A tip reference ``p(t)``: positions (m) at times (s) in ``[0, duration]``, held after.

    Subclasses implement :meth:`positions`; all accept any array of times.
    """

    name: str
    duration: float

    def positions(self, t: ArrayLike) -> np.ndarray:  # pragma: no cover - interface
        """Reference tip positions at times ``t (...,)`` -> ``(..., 3)`` in metres."""
        raise NotImplementedError

    def __call__(self, t: ArrayLike) -> np.ndarray:
        return self.positions(t)

    def sample(self, dt: float, duration: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Times ``k dt, k = 0..N`` with ``N = round(duration / dt)`` and positions ``(N+1, 3)``."""
        dt = check_number(dt, "dt (control period, s)", strict=True)
        duration = self.duration if duration is None else check_number(duration, "duration (s)", strict=True)
        n = int(round(duration / dt))
        t = dt * np.arange(n + 1)
        return t, self.positions(t)

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (name, duration, parameters)."""
        return {"name": self.name, "duration": self.duration}


@dataclass(frozen=True)
class AnalyticReference(Reference):
    """One of the paper's references (:data:`TRACKING_KINDS`) with fixed parameters.

    Parameters
    ----------
    kind : str
        One of :data:`TRACKING_KINDS`.
    params : mapping
        The shape parameters of that kind (see :data:`PARAM_RANGES`, metres) and optionally its
        timing constants (see :data:`TIMING`); missing timing constants take the defaults.
    duration : float
        Run length in seconds (default :data:`DEFAULT_DURATION`).
    """

    kind: str
    params: Mapping[str, float]
    duration: float = DEFAULT_DURATION
    _fn: Callable[..., np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in _FORMULAS:
            raise ValueError(f"reference kind must be one of {TRACKING_KINDS}, got {self.kind!r}")
        full = dict(TIMING[self.kind])
        given = dict(self.params)
        allowed = set(PARAM_RANGES[self.kind]) | set(TIMING[self.kind])
        unknown = set(given) - allowed
        if unknown:
            raise ValueError(
                f"{self.kind} reference: unknown parameter(s) {sorted(unknown)}; accepted: {sorted(allowed)}"
            )
        missing = set(PARAM_RANGES[self.kind]) - set(given)
        if missing:
            raise ValueError(f"{self.kind} reference: missing parameter(s) {sorted(missing)}")
        for k, v in given.items():
            full[k] = check_range(v, f"{self.kind} reference: parameter {k}")
        if "T" in full:
            check_number(full["T"], f"{self.kind} reference: period T", strict=True)
        object.__setattr__(self, "params", MappingProxyType(full))
        object.__setattr__(self, "duration", check_number(self.duration, "duration (s)", strict=True))
        object.__setattr__(self, "_fn", _FORMULAS[self.kind])

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.kind

    def positions(self, t: ArrayLike) -> np.ndarray:
        """Positions ``(..., 3)`` (m) at times ``t (...,)`` (s); ``t`` is clamped to ``[0, duration]``."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        return self._fn(t, self.params)

    def describe(self) -> dict[str, Any]:
        return {"name": self.kind, "duration": self.duration, "params": dict(self.params)}


@dataclass(frozen=True)
class SampledReference(Reference):
    """A reference given by samples, linearly interpolated; held constant outside its time span.

    times : (n,) strictly increasing seconds, starting at 0.  points : (n, 3) metres.
    """

    times: np.ndarray
    points: np.ndarray
    name: str = "file"
    source: str = ""

    def __post_init__(self) -> None:
        t = np.array(self.times, dtype=float)
        p = np.array(self.points, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"{self.name}: times must have shape (n,) with n >= 2, got {t.shape}")
        if p.shape != (t.size, 3):
            raise ValueError(f"{self.name}: points must have shape ({t.size}, 3), got {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError(f"{self.name}: times and points must be finite")
        if np.any(np.diff(t) <= 0):
            raise ValueError(f"{self.name}: times must be strictly increasing")
        if t[0] != 0.0:
            raise ValueError(f"{self.name}: times must start at 0 s, got {t[0]}")
        t.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "points", p)

    @property
    def duration(self) -> float:  # type: ignore[override]
        return float(self.times[-1])

    def positions(self, t: ArrayLike) -> np.ndarray:
        """Linear interpolation of the samples at ``t (...,)`` -> ``(..., 3)``."""
        t = np.asarray(t, dtype=float)
        flat = t.ravel()
        out = np.stack([np.interp(flat, self.times, self.points[:, j]) for j in range(3)], axis=-1)
        return out.reshape(t.shape + (3,))

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "duration": self.duration, "source": self.source, "n_samples": int(self.times.size)}


def sample_params(kind: str, rng: np.random.Generator) -> dict[str, float]:
    """Draw the random shape parameters of ``kind`` uniformly from :data:`PARAM_RANGES`."""
    if kind not in PARAM_RANGES:
        raise ValueError(f"reference kind must be one of {TRACKING_KINDS}, got {kind!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator (use numpy.random.default_rng(seed))")
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PARAM_RANGES[kind].items()}


def make_reference(
    kind: str, rng: np.random.Generator | None = None, duration: float | None = None, **params: float
) -> AnalyticReference:
    """A tracking reference of ``kind``: parameters drawn from ``rng``, overridden by ``params``.

    With ``rng=None`` every shape parameter must be given explicitly.
    """
    drawn = sample_params(kind, rng) if rng is not None else {}
    drawn.update(params)
    return AnalyticReference(kind=kind, params=drawn, duration=DEFAULT_DURATION if duration is None else duration)


# --------------------------------------------------------------------------- CSV files
def load_csv_reference(path: str | os.PathLike[str]) -> SampledReference:
    """Load a reference from a CSV file with header ``t,x,y,z`` (seconds, metres).

    Rows must have four numeric, finite fields; ``t`` strictly increasing.  Times are shifted
    so that the first row is at 0 s.  Errors name the file and the offending line.
    """
    path = Path(path)
    text = read_text(path, "reference file")
    rows = list(csv.reader(text.splitlines()))
    # skip blank lines but keep line numbers (1-based)
    numbered = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not numbered:
        raise ValueError(f"{path}: empty file; expected a header line 't,x,y,z' and data rows")
    line0, header = numbered[0]
    names = [h.strip().lower() for h in header]
    if names != ["t", "x", "y", "z"]:
        raise ValueError(
            f"{path}:{line0}: header must be exactly 't,x,y,z' (seconds, metres), got {','.join(header)!r}"
        )
    data = numbered[1:]
    if len(data) < 2:
        raise ValueError(f"{path}: need at least 2 data rows after the header, got {len(data)}")
    arr = np.empty((len(data), 4))
    for k, (line, row) in enumerate(data):
        if len(row) != 4:
            raise ValueError(f"{path}:{line}: expected 4 comma-separated values t,x,y,z, got {len(row)}: {row!r}")
        for j, cell in enumerate(row):
            try:
                v = float(cell)
            except ValueError:
                raise ValueError(f"{path}:{line}: column {names[j]} is not a number: {cell.strip()!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"{path}:{line}: column {names[j]} is {cell.strip()} (NaN or inf is not allowed)")
            arr[k, j] = v
        if k > 0 and arr[k, 0] <= arr[k - 1, 0]:
            raise ValueError(
                f"{path}:{line}: time t = {arr[k, 0]:g} s is not greater than the previous row's "
                f"{arr[k - 1, 0]:g} s; t must be strictly increasing"
            )
    t = arr[:, 0] - arr[0, 0]
    return SampledReference(times=t, points=arr[:, 1:], name=path.stem, source=str(path))


# ----------------------------------------------------------------------- reachability
@dataclass(frozen=True)
class ReachabilityReport:
    """Result of :func:`check_reachability`.

    residual : (n,) distance (m) from each point to the closest reachable tip position found.
    q : (n, nq) the best actuation found per point (inside the limits).
    tol : float, points with ``residual > tol`` are reported unreachable.
    """

    residual: np.ndarray
    q: np.ndarray
    tol: float

    @property
    def unreachable(self) -> np.ndarray:
        """Indices of the unreachable points, shape (n_bad,)."""
        return np.flatnonzero(self.residual > self.tol)

    @property
    def n_unreachable(self) -> int:
        return int(self.unreachable.size)

    @property
    def ok(self) -> bool:
        return self.n_unreachable == 0

    def to_dict(self, times: np.ndarray | None = None) -> dict[str, Any]:
        """JSON-ready summary: counts, largest miss (m), and the first few offending times/indices."""
        bad = self.unreachable
        out: dict[str, Any] = {
            "n_points": int(self.residual.size),
            "n_unreachable": int(bad.size),
            "max_distance_m": float(self.residual.max(initial=0.0)),
            "tol_m": self.tol,
        }
        if bad.size:
            first = bad[:20]
            if times is not None:
                out["unreachable_times_s"] = [round(float(times[i]), 6) for i in first]
            else:
                out["unreachable_indices"] = [int(i) for i in first]
        return out


def _batched_lm(spec: RobotSpec, targets: np.ndarray, q: np.ndarray, iters: int) -> tuple[np.ndarray, np.ndarray]:
    """Projected Levenberg-Marquardt on ``min ||tip(q) - target||`` within the limits, batched.

    targets (B, 3), q (B, nq) starts.  Returns (q (B, nq), residual (B,)).
    """
    nq = spec.nq
    lo, hi = spec.q_min, spec.q_max
    mu = np.full(q.shape[0], 1e-3)
    r = targets - tip(spec, q)
    cost = np.einsum("bi,bi->b", r, r)
    eye = np.eye(nq)
    for _ in range(iters):
        J = jacobian(spec, q, points_per_segment=1)[..., -3:, :]  # (B, 3, nq)
        JtJ = np.einsum("bik,bil->bkl", J, J)
        g = np.einsum("bik,bi->bk", J, r)
        A = JtJ + mu[:, None, None] * (np.einsum("bkk->bk", JtJ)[:, :, None] * eye + 1e-6 * eye)
        step = np.linalg.solve(A, g[..., None])[..., 0]
        q_new = np.clip(q + step, lo, hi)
        r_new = targets - tip(spec, q_new)
        cost_new = np.einsum("bi,bi->b", r_new, r_new)
        better = cost_new < cost
        q = np.where(better[:, None], q_new, q)
        r = np.where(better[:, None], r_new, r)
        cost = np.where(better, cost_new, cost)
        mu = np.where(better, mu * 0.3, mu * 5.0)
        mu = np.clip(mu, 1e-9, 1e9)
    return q, np.sqrt(cost)


def check_reachability(
    spec: RobotSpec,
    points: ArrayLike,
    tol: float = 2e-4,
    n_starts: int = 4,
    iters: int = 40,
    seed: int = 0,
) -> ReachabilityReport:
    """Which points can the tip reach inside the actuation limits?

    Solves ``min_q ||tip(q) - p||`` subject to ``q_min <= q <= q_max`` for every point:
    first a batched projected Levenberg-Marquardt from the straight robot and ``n_starts - 1``
    random configurations (all points at once); for points whose residual is still above
    ``tol``, 8 more batched random starts, then ``scipy.optimize.least_squares`` (trust-region
    reflective with bounds) from the best solution found.  A point is reported unreachable when no start
    brings the tip within ``tol`` metres -- a local method, so "unreachable" means "not found",
    but the check is independent of any controller and never assumes reachability.

    points : (n, 3) metres.  Returns a :class:`ReachabilityReport`.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError(f"points must be a finite array of shape (n, 3), got shape {pts.shape}")
    n = pts.shape[0]
    rng = np.random.default_rng(seed)
    starts = [np.zeros(spec.nq)] + [rng.uniform(spec.q_min, spec.q_max) * 0.5 for _ in range(n_starts - 1)]
    best_q = np.zeros((n, spec.nq))
    best_r = np.full(n, np.inf)
    for q0 in starts:
        q, res = _batched_lm(spec, pts, np.broadcast_to(q0, (n, spec.nq)).copy(), iters)
        better = res < best_r
        best_q[better] = q[better]
        best_r[better] = res[better]
        if np.all(best_r <= tol):
            break
    bad = np.flatnonzero(best_r > tol)
    if bad.size:  # more batched random starts on the points still off
        for _ in range(8):
            q0 = rng.uniform(spec.q_min, spec.q_max, size=(bad.size, spec.nq))
            q, res = _batched_lm(spec, pts[bad], q0, iters)
            better = res < best_r[bad]
            best_q[bad[better]] = q[better]
            best_r[bad[better]] = res[better]
        bad = bad[best_r[bad] > tol]
    for i in bad:  # bound-constrained trust region (proper KKT handling) from the best start
        p = pts[i]

        def fun(q: np.ndarray, p: np.ndarray = p) -> np.ndarray:
            miss: np.ndarray = tip(spec, q) - p
            return miss

        def jac(q: np.ndarray) -> np.ndarray:
            return jacobian(spec, q, points_per_segment=1)[-3:, :]

        sol = least_squares(
            fun,
            best_q[i],
            jac=jac,
            bounds=(spec.q_min, spec.q_max),
            method="trf",
            xtol=1e-10,
            ftol=1e-10,
            max_nfev=100,
        )
        q_sol = np.clip(sol.x, spec.q_min, spec.q_max)
        r = float(np.linalg.norm(tip(spec, q_sol) - p))
        if r < best_r[i]:
            best_r[i], best_q[i] = r, q_sol
    best_r.setflags(write=False)
    best_q.setflags(write=False)
    return ReachabilityReport(residual=best_r, q=best_q, tol=float(tol))
