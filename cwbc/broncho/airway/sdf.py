"""Signed distances of the lumen: round cones (:func:`round_cone_sd`) and their union, evaluated
over spatially sorted chunks against only the cones that can be nearest (exact).  Ordinary signed
distances here are negative inside a cone; :meth:`cwbc.broncho.airway.Airway.signed_distance`
flips the sign (positive inside the lumen), and :meth:`~cwbc.broncho.airway.Airway.sdf_grid`
samples it on a :class:`cwbc.geometry.GridSDF` for fast trilinear lookups."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["round_cone_sd", "GridFill"]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


def _cone_arrays(a: np.ndarray, b: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> dict[str, np.ndarray]:
    """Precompute the shape-only terms of round cones ``(S,)``; degenerate ones (one end
    sphere inside the other, or zero length) become spheres of the larger end."""
    ba = b - a
    l2 = np.einsum("si,si->s", ba, ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    degenerate = a2 <= 1e-12 * np.maximum(l2, 1e-300)
    cone = ~degenerate
    big_is_b = r2 > r1
    sph_c = np.where(big_is_b[:, None], b, a)[degenerate]
    sph_r = np.maximum(r1, r2)[degenerate]
    a, ba, l2, rr, a2, r1, r2 = a[cone], ba[cone], l2[cone], rr[cone], a2[cone], r1[cone], r2[cone]
    lo = np.minimum(a - r1[:, None], a + ba - r2[:, None])
    hi = np.maximum(a + r1[:, None], a + ba + r2[:, None])
    return {
        "lo": _frozen(lo.reshape(-1, 3)),
        "hi": _frozen(hi.reshape(-1, 3)),
        "a": _frozen(a),
        "ba": _frozen(ba),
        "l2": _frozen(l2),
        "il2": _frozen(1.0 / l2),
        "rr": _frozen(rr),
        "a2": _frozen(a2),
        "r1": _frozen(r1),
        "r2": _frozen(r2),
        "aba": _frozen(np.einsum("si,si->s", a, ba)),
        "aa": _frozen(np.einsum("si,si->s", a, a)),
        "k0": _frozen(np.sign(rr) * rr * rr),
        "sph_c": _frozen(sph_c.reshape(-1, 3)),
        "sph_r": _frozen(sph_r),
    }


def _cones_sd(p: np.ndarray, c: Mapping[str, np.ndarray]) -> np.ndarray:
    """Ordinary signed distances (negative inside) of points ``p (N, 3)`` to each round cone,
    ``(N, S)``; exact (I. Quilez's closed form of the round cone, one square root per pair)."""
    pp = np.einsum("ni,ni->n", p, p)[:, None]
    y = p @ c["ba"].T - c["aba"]  # (p - a) . (b - a)
    pa2 = pp - 2.0 * (p @ c["a"].T) + c["aa"]  # |p - a|^2
    l2 = c["l2"]
    x2 = l2 * (l2 * pa2 - y * y)  # |(p - a) l2 - (b - a) y|^2
    np.maximum(x2, 0.0, out=x2)
    z = y - l2
    y2 = y * y * l2
    z2 = z * z * l2
    k = c["k0"] * x2
    a2 = c["a2"]
    il2 = c["il2"]
    near_b = np.sign(z) * a2 * z2 > k  # closest to the end sphere at b
    near_a = ~near_b & (np.sign(y) * a2 * y2 < k)  # closest to the end sphere at a
    side = ~(near_b | near_a)  # closest to the lateral surface
    arg: np.ndarray = np.where(near_b, x2 + z2, np.where(near_a, x2 + y2, x2 * (a2 * il2)))
    np.sqrt(arg, out=arg)
    arg += np.where(side, y * c["rr"], 0.0)
    arg *= il2
    arg -= np.where(near_b, c["r2"], c["r1"])
    return arg


def round_cone_sd(points: ArrayLike, a: ArrayLike, b: ArrayLike, r1: float, r2: float) -> np.ndarray:
    """Ordinary signed distance (negative inside, metres) from ``points (..., 3)`` to the round
    cone with end centres ``a``, ``b`` (3,) and end radii ``r1``, ``r2`` (> 0); shape ``(...)``."""
    p = _points(points)
    a = np.asarray(a, dtype=float).reshape(1, 3)
    b = np.asarray(b, dtype=float).reshape(1, 3)
    c = _cone_arrays(a, b, np.array([float(r1)]), np.array([float(r2)]))
    flat = p.reshape(-1, 3)
    return _union_sd(flat, c).reshape(p.shape[:-1])


_CONE_KEYS = ("a", "ba", "l2", "il2", "rr", "a2", "r1", "r2", "aba", "aa", "k0")


def _spread3(v: np.ndarray) -> np.ndarray:
    """Spread the low 10 bits of ``v`` to every third bit (Morton code helper)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x30000FF
    v = (v | (v << 8)) & 0x300F00F
    v = (v | (v << 4)) & 0x30C30C3
    return (v | (v << 2)) & 0x9249249


def _morton(q: np.ndarray) -> np.ndarray:
    """Morton (Z-curve) codes of quantized points ``q (N, 3)`` (10 bits per axis)."""
    return _spread3(q[:, 0]) | (_spread3(q[:, 1]) << 1) | (_spread3(q[:, 2]) << 2)


def _compact3(v: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_spread3`: every third bit of ``v`` packed into the low 10 bits."""
    v = v & 0x9249249
    v = (v | (v >> 2)) & 0x30C30C3
    v = (v | (v >> 4)) & 0x300F00F
    v = (v | (v >> 8)) & 0x30000FF
    return (v | (v >> 16)) & 0x3FF


def _chunk_min(p: np.ndarray, c: Mapping[str, np.ndarray]) -> np.ndarray:
    """The union's ordinary signed distance of one spatially compact chunk ``p (n, 3)`` (without
    the spheres): only the cones whose bounding box is within ``U = min_j sd_j(centre) + chunk
    radius`` of the chunk's box are evaluated (the union's distance is 1-Lipschitz, so no other
    cone can be the minimum)."""
    plo, phi = p.min(axis=0), p.max(axis=0)
    ctr = 0.5 * (plo + phi)
    u = _cones_sd(ctr[None], c)[0].min() + 0.5 * float(np.linalg.norm(phi - plo))
    gap = np.maximum(np.maximum(c["lo"] - phi, plo - c["hi"]), 0.0)
    keep = np.einsum("si,si->s", gap, gap) <= u * u if u > 0 else np.all(gap == 0.0, axis=1)
    sub = {k: c[k][keep] for k in _CONE_KEYS}
    out: np.ndarray = _cones_sd(p, sub).min(axis=1)
    return out


def _with_spheres(flat: np.ndarray, out: np.ndarray, c: Mapping[str, np.ndarray]) -> np.ndarray:
    """``out`` lowered to the distance of the degenerate cones (spheres) where that is smaller."""
    if c["sph_r"].shape[0]:
        d = np.linalg.norm(flat[:, None, :] - c["sph_c"][None], axis=-1) - c["sph_r"]
        out = np.minimum(out, d.min(axis=1))
    return out


def _union_sd(flat: np.ndarray, c: Mapping[str, np.ndarray], chunk: int = 512) -> np.ndarray:
    """min over the cones and spheres of ``c`` of the ordinary signed distance, ``(N,)``; exact.

    Points are put in Morton (Z-curve) order and processed in spatially compact chunks of
    ``chunk`` points, each against only the cones that can be nearest (:func:`_chunk_min`).
    Every chunk is one vectorized expression."""
    n = flat.shape[0]
    out = np.full(n, np.inf)
    ns = c["l2"].shape[0]
    if ns and n <= chunk:
        out = _cones_sd(flat, c).min(axis=1)
    elif ns:
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        q = ((flat - lo) * (1023.0 / np.maximum(hi - lo, 1e-12))).astype(np.int64)
        order = np.argsort(_morton(q), kind="stable")
        ps = flat[order]
        res = np.empty(n)
        for i in range(0, n, chunk):
            res[i : i + chunk] = _chunk_min(ps[i : i + chunk], c)
        out[order] = res
    return _with_spheres(flat, out, c)


class GridFill:
    """The union's ordinary signed distance at the nodes of a regular grid, computed chunk by
    chunk on demand, **bit for bit as** :func:`_union_sd` **gives it on all nodes at once**.

    ``axes``: the node coordinates along x, y, z (the grid's nodes are their product, in C
    order); ``c`` the cones; ``negate``: return the values negated (positive inside the lumen, as
    :meth:`~cwbc.broncho.airway.Airway.signed_distance`).  Calling it with flat node indices
    ``(n,)`` returns ``(nodes, values)``: every node of the chunks that hold them and its value.  The chunks are those of
    :func:`_union_sd` over the whole node array (the same Morton order of the same quantized
    coordinates, the same 512 nodes per chunk), each evaluated by the same :func:`_chunk_min`,
    so a node's value does not depend on which nodes were asked for before or with it (a chunk
    of another size can round differently: numpy's matrix products take another BLAS kernel for
    a single row or column).  Grids of more than 1024 nodes on an axis (whose quantized
    coordinates collide) or with at most one chunk are computed whole on the first call."""

    CHUNK = 512

    def __init__(
        self, axes: tuple[np.ndarray, np.ndarray, np.ndarray], c: Mapping[str, np.ndarray], negate: bool = False
    ) -> None:
        self.axes = tuple(np.asarray(a, dtype=float) for a in axes)
        self.c = c
        self.negate = bool(negate)
        self.shape = tuple(len(a) for a in self.axes)
        self.size = int(np.prod(self.shape))
        self._codes: np.ndarray | None = None
        self._spread: list[np.ndarray] = []
        self._node_of_q: list[np.ndarray] = []
        if c["l2"].shape[0] == 0 or self.size <= self.CHUNK:
            return
        lo = np.array([a[0] for a in self.axes])  # the nodes' min and max, as _union_sd takes them
        hi = np.array([a[-1] for a in self.axes])
        scale = 1023.0 / np.maximum(hi - lo, 1e-12)
        qs = [((a - lo[k]) * scale[k]).astype(np.int64) for k, a in enumerate(self.axes)]
        if any(np.any(np.diff(q) <= 0) for q in qs):
            return  # colliding codes: the order of ties is the stable sort's; compute the grid whole
        self._spread = [(_spread3(q) << k).astype(np.int32) for k, q in enumerate(qs)]  # codes < 2^30
        for q, n in zip(qs, self.shape, strict=True):
            inv = np.full(1024, -1, dtype=np.intp)
            inv[q] = np.arange(n)
            self._node_of_q.append(inv)
        sx, sy, sz = self._spread
        codes = sx[:, None, None] | sy[None, :, None] | sz[None, None, :]
        self._codes = np.sort(codes.reshape(-1))  # unique, so this is the order of _union_sd

    def _points(self, flat: np.ndarray) -> np.ndarray:
        i, j, k = np.unravel_index(flat, self.shape)
        return np.stack([self.axes[0][i], self.axes[1][j], self.axes[2][k]], axis=-1)

    def __call__(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._codes is None:  # the whole grid at once
            flat = np.arange(self.size)
            return flat, self._signed(_union_sd(self._points(flat), self.c))
        i, j, k = np.unravel_index(np.asarray(nodes, dtype=np.intp), self.shape)
        sx, sy, sz = self._spread
        rank = np.searchsorted(self._codes, sx[i] | sy[j] | sz[k])  # int32, as the sorted codes (no conversion)
        out_nodes, out_vals = [], []
        for ch in np.unique(rank // self.CHUNK):
            code = self._codes[ch * self.CHUNK : (ch + 1) * self.CHUNK].astype(np.int64)
            idx = [self._node_of_q[a][_compact3(code >> a)] for a in range(3)]
            flat = np.ravel_multi_index(idx, self.shape)
            p = self._points(flat)
            out_nodes.append(flat)
            out_vals.append(_with_spheres(p, _chunk_min(p, self.c), self.c))
        return np.concatenate(out_nodes), self._signed(np.concatenate(out_vals))

    def _signed(self, v: np.ndarray) -> np.ndarray:
        return np.negative(v) if self.negate else v


def _points(points: ArrayLike) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("points must be an array of numbers with shape (..., 3) (metres)") from None
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3) (metres), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or inf")
    return p
