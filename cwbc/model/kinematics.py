"""Batch backbone kinematics in numpy: closed-form constant curvature and an arc-length ODE.

Every segment has a constant body-frame curvature ``u = (ux, uy, 0)`` (see
:mod:`cwbc.robot` for the map from actuation).  Along the arc length ``s`` its
frame ``(p, R)`` obeys

    p' = R e3,    R' = R [u]x,

so, from the segment's base frame ``(p0, R0)``,

    R(s) = R0 exp(s [u]x),
    p(s) = p0 + R0 (integral_0^s exp(sigma [u]x) d sigma) e3.

With ``theta = |u| s``, ``A = sin(theta)/theta`` and ``B = (1 - cos theta)/theta^2``
the exponential map is ``I + s A [u]x + s^2 B [u]x^2`` and, because ``u_z = 0``,
the position reduces to ``p_local = (s^2 B uy, -s^2 B ux, s A)``.  ``A`` and
``B`` are evaluated through ``numpy.sinc`` (``B = sinc(theta/2)^2 / 2``), so the
straight robot (``u = 0``) is exact and nothing divides by zero.

Shapes: ``q (..., nq)``; backbone points ``(..., m, 3)`` with
``m = n_segments * points_per_segment``; frames ``(..., m, 3, 3)``.  Points are
at ``s = l j / pps, j = 1..pps`` within each segment; the base is not included
and the last point is the tip.
"""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike

from ..robot import RobotSpec

__all__ = [
    "backbone",
    "tip",
    "closed_form",
    "integrate_ode",
    "check_points_per_segment",
    "METHODS",
]

METHODS = ("closed-form", "ode")


def check_points_per_segment(points_per_segment: object) -> int:
    if isinstance(points_per_segment, bool) or not isinstance(points_per_segment, (int, np.integer)):
        raise ValueError(f"points_per_segment must be an integer >= 1, got {points_per_segment!r}")
    if points_per_segment < 1:
        raise ValueError(f"points_per_segment must be an integer >= 1, got {points_per_segment}")
    return int(points_per_segment)


def _hat_u(u: np.ndarray) -> np.ndarray:
    """[u]x for u with u_z = 0: shape (..., 3) -> (..., 3, 3)."""
    ux, uy = u[..., 0], u[..., 1]
    z = np.zeros_like(ux)
    return np.stack(
        [
            np.stack([z, z, uy], axis=-1),
            np.stack([z, z, -ux], axis=-1),
            np.stack([-uy, ux, z], axis=-1),
        ],
        axis=-2,
    )


def _sinc_terms(k2: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``s A`` and ``s^2 B`` for ``theta = |u| s``, exact (no cancellation, no division by
    zero) down to ``theta = 0``.

    With ``w = sin(theta/2) / |u| = (s/2) sinc(theta/2)`` and ``c = cos(theta/2)``:
    ``s A = sin(theta)/|u| = 2 w c`` and ``s^2 B = (1 - cos theta)/|u|^2 = 2 w^2``.
    """
    half = np.sqrt(k2) * s * (0.5 / np.pi)  # theta / (2 pi)
    w = (0.5 * s) * np.sinc(half)
    c = np.cos(np.pi * half)
    return 2.0 * w * c, 2.0 * w * w


def _local_points(u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Positions at arc lengths ``s`` relative to a segment's base frame.

    u: (..., 3) curvature (u_z = 0); s: (..., n).  Returns (..., n, 3).  Uses
    ``p = s e3 + s^2 B [u] e3 + s^3 C [u]^2 e3 = (s^2 B uy, -s^2 B ux, s A)``.
    """
    ux = u[..., None, 0]
    uy = u[..., None, 1]
    sa, s2b = _sinc_terms(ux * ux + uy * uy, s)
    return np.stack([s2b * uy, -s2b * ux, sa], axis=-1)


def _local_points_uniform(u: np.ndarray, lengths: np.ndarray, pps: int) -> np.ndarray:
    """:func:`_local_points` at the equally spaced ``s_j = l j / pps, j = 1..pps``.

    Only one sine and cosine per segment: with ``a = theta_1 / 2`` (half the bending angle
    of one sub-interval) and ``x = cos a``, the Chebyshev recurrences give
    ``cos(j a) = T_j(x)`` and ``sin(j a) = U_{j-1}(x) sin a`` (stable for ``|x| <= 1``).
    u: (..., 3), lengths: (...,).  Returns (..., pps, 3).
    """
    ux, uy = u[..., 0], u[..., 1]
    k = np.sqrt(ux * ux + uy * uy)
    h = lengths / pps
    half = k * h * (0.5 / np.pi)
    w1 = (0.5 * h) * np.sinc(half)  # sin(a) / k, exact at k = 0
    x = np.cos(np.pi * half)
    # rows: T_j (Chebyshev, first kind) and U_j (second kind) share one recurrence
    TU = np.empty((pps + 1, 2) + ux.shape)
    TU[0] = 1.0
    TU[1, 0] = x
    TU[1, 1] = 2.0 * x
    x2 = 2.0 * x
    for j in range(2, pps + 1):
        np.subtract(x2 * TU[j - 1], TU[j - 2], out=TU[j])
    w = np.moveaxis(TU[:pps, 1] * w1, 0, -1)  # (..., pps): sin(j a) / k
    c = np.moveaxis(TU[1:, 0], 0, -1)  # cos(j a)
    s2b = 2.0 * w * w
    return np.stack([s2b * uy[..., None], -s2b * ux[..., None], 2.0 * w * c], axis=-1)


def _local_rotations(u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotations ``exp(s [u]x) = I + s A [u]x + s^2 B [u]x^2``; u (..., 3), s (..., n) -> (..., n, 3, 3)."""
    ux = u[..., None, 0]
    uy = u[..., None, 1]
    k2 = ux * ux + uy * uy
    sa, s2b = _sinc_terms(k2, s)
    r00 = 1 - s2b * uy * uy
    r11 = 1 - s2b * ux * ux
    r22 = 1 - s2b * k2
    r01 = s2b * ux * uy
    r02 = sa * uy
    r12 = -sa * ux
    return np.stack(
        [
            np.stack([r00, r01, r02], axis=-1),
            np.stack([r01, r11, r12], axis=-1),
            np.stack([-r02, -r12, r22], axis=-1),
        ],
        axis=-2,
    )


def _chain(p_loc: np.ndarray, R_loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain per-segment local frames into world frames.

    p_loc (..., nseg, n, 3), R_loc (..., nseg, n, 3, 3) relative to each segment's base; the
    last sample of every segment is its end frame.  Returns world p (..., nseg*n, 3) and
    R (..., nseg*n, 3, 3).
    """
    nseg, n = p_loc.shape[-3], p_loc.shape[-2]
    batch = p_loc.shape[:-3]
    p_out = np.empty(batch + (nseg, n, 3))
    R_out = np.empty(batch + (nseg, n, 3, 3))
    p_out[..., 0, :, :] = p_loc[..., 0, :, :]
    R_out[..., 0, :, :, :] = R_loc[..., 0, :, :, :]
    for i in range(1, nseg):
        Rb = R_out[..., i - 1, -1, :, :]  # (..., 3, 3)
        pb = p_out[..., i - 1, -1, :]  # (..., 3)
        p_out[..., i, :, :] = pb[..., None, :] + np.einsum("...ij,...nj->...ni", Rb, p_loc[..., i, :, :])
        R_out[..., i, :, :, :] = np.einsum("...ij,...njk->...nik", Rb, R_loc[..., i, :, :, :])
    return p_out.reshape(batch + (nseg * n, 3)), R_out.reshape(batch + (nseg * n, 3, 3))


def closed_form(
    spec: RobotSpec, q: ArrayLike, points_per_segment: int = 10, frames: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Closed-form constant-curvature backbone.

    q: (..., nq).  Returns points (..., m, 3), or (points, rotations (..., m, 3, 3)) when
    ``frames=True``.
    """
    pps = check_points_per_segment(points_per_segment)
    q = spec.validate_q(q)
    lengths = spec.lengths(q)  # (..., nseg)
    u = spec.curvatures(q)  # (..., nseg, 3)
    p_loc = _local_points_uniform(u, lengths, pps)  # (..., nseg, pps, 3)
    if frames:
        s = lengths[..., None] * (np.arange(1, pps + 1) / pps)
        return _chain(p_loc, _local_rotations(u, s))
    # points only: the rotation is needed only at each segment's end
    R_end = _local_rotations(u, lengths[..., None])[..., 0, :, :]
    return _chain_points(p_loc, R_end)


def _chain_points(p_loc: np.ndarray, R_end: np.ndarray) -> np.ndarray:
    """Like :func:`_chain` but only positions; R_end (..., nseg, 3, 3) are the local end rotations."""
    nseg, n = p_loc.shape[-3], p_loc.shape[-2]
    batch = p_loc.shape[:-3]
    out = np.empty(batch + (nseg, n, 3))
    out[..., 0, :, :] = p_loc[..., 0, :, :]
    Rb = R_end[..., 0, :, :]
    for i in range(1, nseg):
        pb = out[..., i - 1, -1, :]
        out[..., i, :, :] = pb[..., None, :] + np.matmul(p_loc[..., i, :, :], np.swapaxes(Rb, -1, -2))
        if i + 1 < nseg:
            Rb = np.matmul(Rb, R_end[..., i, :, :])
    return out.reshape(batch + (nseg * n, 3))


def integrate_ode(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = 10,
    ds: float = 1e-3,
    frames: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Backbone by fixed-step RK4 integration of ``p' = R e3, R' = R [u]x`` along the arc length.

    Batched the way Kasaei et al. (2025) batch their ODE solver across samples with
    different lengths: within every sub-interval between two output points, all samples are
    stepped as many times as the longest one needs; each sample's step is
    ``min(ds, remaining)``, so it lands exactly on its own end point and holds its last
    valid state afterwards (zero-length steps).

    q: (..., nq); ds: maximum step in metres.  Returns points (..., m, 3), or
    (points, rotations (..., m, 3, 3)) when ``frames=True``.
    """
    pps = check_points_per_segment(points_per_segment)
    ds = float(ds)
    if not np.isfinite(ds) or ds <= 0:
        raise ValueError(f"ds (ODE step) must be a positive number of metres, got {ds}")
    q = spec.validate_q(q)
    batch = q.shape[:-1]
    lengths = spec.lengths(q)  # (..., nseg)
    hat = _hat_u(spec.curvatures(q))  # (..., nseg, 3, 3)
    p = np.zeros(batch + (3,))
    R = np.broadcast_to(np.eye(3), batch + (3, 3)).copy()
    pts = np.empty(batch + (spec.n_segments, pps, 3))
    rots = np.empty(batch + (spec.n_segments, pps, 3, 3) if frames else (0,))
    for i in range(spec.n_segments):
        sub = lengths[..., i] / pps  # (...,) length of each sub-interval
        n_steps = int(np.ceil(np.max(sub, initial=0.0) / ds - 1e-12)) if sub.size else 0
        U = hat[..., i, :, :]
        for j in range(pps):
            remaining = sub.copy()
            for _ in range(n_steps):
                h = np.minimum(ds, remaining)
                remaining = remaining - h
                p, R = _rk4_step(p, R, U, h)
            pts[..., i, j, :] = p
            if frames:
                rots[..., i, j, :, :] = R
    m = spec.n_segments * pps
    pts = pts.reshape(batch + (m, 3))
    if frames:
        return pts, rots.reshape(batch + (m, 3, 3))
    return pts


def _rk4_step(p: np.ndarray, R: np.ndarray, U: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One classical RK4 step of p' = R e3, R' = R U with per-sample step h (...,)."""
    hR = h[..., None, None]
    hp = h[..., None]
    k1R = R @ U
    k1p = R[..., :, 2]
    R2 = R + 0.5 * hR * k1R
    k2R = R2 @ U
    k2p = R2[..., :, 2]
    R3 = R + 0.5 * hR * k2R
    k3R = R3 @ U
    k3p = R3[..., :, 2]
    R4 = R + hR * k3R
    k4R = R4 @ U
    k4p = R4[..., :, 2]
    R_new = R + hR / 6.0 * (k1R + 2 * k2R + 2 * k3R + k4R)
    p_new = p + hp / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
    return p_new, R_new


@overload
def backbone(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = ...,
    method: str = ...,
    ds: float = ...,
    frames: Literal[False] = ...,
) -> np.ndarray: ...


@overload
def backbone(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = ...,
    method: str = ...,
    ds: float = ...,
    *,
    frames: Literal[True],
) -> tuple[np.ndarray, np.ndarray]: ...


def backbone(
    spec: RobotSpec,
    q: ArrayLike,
    points_per_segment: int = 10,
    method: str = "closed-form",
    ds: float = 1e-3,
    frames: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Backbone points of the robot for actuation ``q``.

    Parameters
    ----------
    spec : RobotSpec
    q : array (..., nq)
        Actuation ``[dL, c1, c2]`` per segment, metres.  Evaluated as given (limits are not
        enforced here; use ``spec.check`` or ``spec.clip``).
    points_per_segment : int
        Points per segment (pps); ``m = n_segments * pps``.
    method : "closed-form" | "ode"
        Exact constant-curvature solution, or fixed-step RK4 along the arc length.
    ds : float
        Maximum ODE step in metres (``method="ode"`` only).
    frames : bool
        Also return the rotation at every point.

    Returns
    -------
    points : array (..., m, 3), and rotations (..., m, 3, 3) when ``frames=True``.
    """
    if method == "closed-form":
        return closed_form(spec, q, points_per_segment, frames=frames)
    if method == "ode":
        return integrate_ode(spec, q, points_per_segment, ds=ds, frames=frames)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def tip(spec: RobotSpec, q: ArrayLike, method: str = "closed-form", ds: float = 1e-3) -> np.ndarray:
    """Tip position, shape (..., 3)."""
    return backbone(spec, q, points_per_segment=1, method=method, ds=ds)[..., -1, :]
