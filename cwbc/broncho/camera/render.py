"""Rendering the lumen seen by the tip camera: z-depth, hit mask and the shaded endoscope image
(:func:`render_depth`, :class:`DepthFrame`), and the wall's normals (:func:`sdf_normals`).

Rendering
---------
:func:`render_depth` casts one ray per pixel from the camera centre, which must be inside the
lumen (otherwise it returns ``inside=False``: depth ``near``, ``hit`` all True, black image,
no exception; the caller logs a wall contact).  The lumen is a union of round cones
(:mod:`cwbc.broncho.airway`).  Only the cones whose bounding sphere meets the viewing
pyramid cut at the far plane are kept; inside that pyramid their union *is* the lumen, so the
culling is exact.  Two methods:

* ``"analytic"`` (default): each ray is intersected in closed form with the kept round cones
  whose bounding sphere it meets (two end spheres and the conical side, each a quadratic; a
  round cone is convex, so the ray meets it in one interval).  The ray leaves the lumen where
  the chain of overlapping intervals that starts at the camera ends.  Exact to rounding
  (the rendered wall points have ``|signed_distance| < 1e-9`` m); ``steps`` counts the
  chain-extension passes.  Roughly 20-40 ms for 128 x 128 on one core in the nominal tree
  (median about 26 ms over the nine poses of ``benchmarks/bench_camera.py``); the cost grows
  with the number of cones in view, so a shorter ``far`` or ``branches=`` (the route) makes
  it cheaper.
* ``"sphere"``: sphere tracing of the kept cones' union signed distance (a lower bound of the
  clearance inside, so every step is safe), dropping converged rays each step; it stops
  where the distance is below ``eps`` (so depths are short by up to about ``eps`` /
  cos(incidence)) or after ``max_steps``.  A cross-check, several times slower.

The shaded ``intensity`` imitates an endoscope with the light at the lens: Lambert
``cos(incidence) / range**2``, auto-exposed so that the 99th percentile of the wall pixels is
1, clipped and gamma-encoded (exponent 1/1.5, our choice: milder than sRGB's 1/2.2, so that
the openings stay dark).  Walls far away, and the open lumen beyond ``far``, are dark: the
openings of the next bronchi are the dark blobs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import check_int, check_range
from ..airway import Airway
from ..airway.sdf import _cone_arrays, _union_sd
from .pinhole import CameraPose, PinholeCamera, _finite_array, _readonly

__all__ = ["RENDER_METHODS", "DepthFrame", "render_depth", "sdf_normals"]

#: Ray casting methods of :func:`render_depth`.
RENDER_METHODS = ("analytic", "sphere")

_GAMMA = 1.0 / 1.5  # display gamma exponent of the shaded image (our choice: the openings stay dark)


_EXPOSURE_PERCENTILE = 99.0  # auto-exposure: this percentile of the wall pixels maps to 1


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One rendered frame.  ``depth (H, W)``: true z-depth, metres (``far`` where ``hit`` is
    False); ``hit (H, W)``: the ray met the wall at a depth ``<= far``; ``intensity (H, W)``:
    the shaded endoscope image in [0, 1], shaded when first read (the navigation reads only
    the depth; the figures and GIFs read the image); ``steps``: ray-casting passes used;
    ``inside``: the camera centre was inside the lumen (when False: depth ``near``, hit all
    True, intensity 0).  ``shading``: the image, or the :class:`_Shading` that makes it."""

    depth: np.ndarray
    hit: np.ndarray
    shading: np.ndarray | _Shading = field(repr=False)
    camera: PinholeCamera
    pose: CameraPose
    steps: int
    inside: bool

    @property
    def intensity(self) -> np.ndarray:
        """The shaded image (H, W) in [0, 1] (shaded on the first read, then kept)."""
        img = self.shading
        if isinstance(img, _Shading):
            img = img()
            object.__setattr__(self, "shading", img)
        return img

    def points_world(self) -> np.ndarray:
        """(H, W, 3) world points of the depth image (the wall where ``hit``)."""
        return self.pose.to_world(self.camera.back_project(self.depth))


@dataclass(frozen=True)
class _Cones:
    """The kept round cones of one render, with their ray-casting terms (all (S,) or (S, 3))."""

    a: np.ndarray
    b: np.ndarray
    r1: np.ndarray
    r2: np.ndarray
    u: np.ndarray  # unit axis a -> b
    length: np.ndarray
    sphi: np.ndarray  # sine of the half-angle (positive: narrowing toward b)
    cphi: np.ndarray
    lateral: np.ndarray  # bool: has a conical side (not one sphere inside the other)


def _cone_terms(a: np.ndarray, b: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> _Cones:
    ba = b - a
    length = np.linalg.norm(ba, axis=1)
    rr = r1 - r2
    lateral = length > np.abs(rr) * (1.0 + 1e-12) + 1e-15
    # a degenerate round cone is its larger end sphere: put both "ends" there
    big_b = r2 > r1
    c = np.where(big_b[:, None], b, a)
    rbig = np.maximum(r1, r2)
    a = np.where(lateral[:, None], a, c)
    b = np.where(lateral[:, None], b, c)
    r1 = np.where(lateral, r1, rbig)
    r2 = np.where(lateral, r2, rbig)
    safe_len = np.where(lateral, length, 1.0)
    u = np.where(lateral[:, None], ba / safe_len[:, None], np.array([0.0, 0.0, 1.0]))
    sphi = np.where(lateral, rr / safe_len, 0.0)
    cphi = np.sqrt(np.maximum(1.0 - sphi * sphi, 0.0))
    return _Cones(a, b, r1, r2, u, np.where(lateral, length, 0.0), sphi, cphi, lateral)


def _select_cones(airway: Airway, branches: Iterable[str] | None, camera: PinholeCamera, pose: CameraPose) -> _Cones:
    """The round cones of ``branches`` whose bounding sphere meets the viewing frustum cut at ``far``."""
    a, b, r1, r2, owner = airway._cones["raw"]
    if branches is not None:
        names = list(branches)
        airway._subset(names)  # validates the names (clear error for unknown ones)
        idx = np.array([airway._index[n] for n in names])
        m = np.isin(owner, idx)
        a, b, r1, r2 = a[m], b[m], r1[m], r2[m]
    centre = 0.5 * (a + b)
    rho = 0.5 * np.linalg.norm(b - a, axis=1) + np.maximum(r1, r2)
    mc = (centre - pose.position) @ pose.rotation  # camera frame
    tx = 0.5 * camera.width / camera.focal
    ty = 0.5 * camera.height / camera.focal
    nx = 1.0 / math.sqrt(1.0 + tx * tx)
    ny = 1.0 / math.sqrt(1.0 + ty * ty)
    keep = (
        (nx * (np.abs(mc[:, 0]) - tx * mc[:, 2]) <= rho)
        & (ny * (np.abs(mc[:, 1]) - ty * mc[:, 2]) <= rho)
        & (mc[:, 2] <= camera.far + rho)
    )
    return _cone_terms(a[keep], b[keep], r1[keep], r2[keep])


def _cone_origin_terms(o: np.ndarray, c: _Cones) -> dict[str, np.ndarray]:
    """Per-cone terms of the ray / round-cone intersection for rays starting at ``o``, (S,)."""
    wa = o - c.a
    wb = o - c.b
    y0 = np.einsum("si,si->s", wa, c.u)
    waa = np.einsum("si,si->s", wa, wa)
    c2 = c.cphi * c.cphi
    kk = c.r1 - c.sphi * y0
    lat = c.lateral
    return {
        "W": np.concatenate([wa, wb, c.u], axis=0),  # (3S, 3): d.(o - a), d.(o - b), d.u by one product
        "ca": waa - c.r1 * c.r1,
        "cb": np.einsum("si,si->s", wb, wb) - c.r2 * c.r2,
        "C": np.where(lat, c2 * (waa - y0 * y0) - kk * kk, 1.0),
        "ya": np.where(lat, c.r1 * c.sphi - y0, 1.0),  # tangency planes, relative to the origin
        "yb": np.where(lat, c.length + c.r2 * c.sphi - y0, 1.0),
        "c2": c2,
        "e": c.sphi * kk - c2 * y0,
    }


def _pair_intervals(
    da: np.ndarray, db: np.ndarray, dy: np.ndarray, pc: dict[str, np.ndarray], k: np.ndarray, wlo: float, whi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Entry / exit ``t`` of rays through round cones ``k``, clipped to ``[wlo, whi]``; empty
    intervals are ``(+inf, -inf)``.  ``da = d.(o - a)``, ``db = d.(o - b)``, ``dy = d.u`` per pair.

    A round cone is the union of its two end spheres and the conical side between the planes of
    the tangency circles, ``cos^2(phi) x^2 <= (r1 - sin(phi) y)^2`` for ``y`` in
    ``[r1 sin(phi), L + r2 sin(phi)]`` (``y`` along the axis from ``a``, ``x`` the distance to
    it); it is convex, so its interval is the hull of the pieces' intervals."""
    inf = np.inf
    ha = da * da - pc["ca"][k]
    hb = db * db - pc["cb"][k]
    sa = np.sqrt(np.abs(ha))
    sb = np.sqrt(np.abs(hb))
    ma = ha >= 0.0
    mb = hb >= 0.0
    t0 = np.minimum(np.where(ma, -da - sa, inf), np.where(mb, -db - sb, inf))
    t1 = np.maximum(np.where(ma, sa - da, -inf), np.where(mb, sb - db, -inf))
    # conical side: A t^2 + 2 Bh t + C <= 0 inside the slab [p0, p3]
    c2 = pc["c2"][k]
    C = pc["C"][k]
    A = c2 - dy * dy
    Bh = c2 * da + pc["e"][k] * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = pc["ya"][k] / dy  # +-inf when parallel to the planes: the slab is all or nothing
        s2 = pc["yb"][k] / dy
        p0 = np.maximum(np.minimum(s1, s2), wlo)
        p3 = np.minimum(np.maximum(s1, s2), whi)
        ok = p0 < p3  # False for NaN and for degenerate cones (ya = yb = 1 gives an empty slab)
        disc = Bh * Bh - A * C
        sq = np.sqrt(np.abs(disc))
        q = -(Bh + np.copysign(sq, Bh))  # stable roots q / A and C / q
        ra = q / A
        rb = C / q
    real = disc >= 0.0
    ra = np.minimum(np.maximum(np.where(real, ra, p0), p0), p3)
    rb = np.minimum(np.maximum(np.where(real, rb, p0), p0), p3)
    ra = np.where(ra == ra, ra, p0)  # NaN (0 / 0) -> no breakpoint
    rb = np.where(rb == rb, rb, p0)
    p1 = np.minimum(ra, rb)
    p2 = np.maximum(ra, rb)

    def neg(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:  # the quadratic <= 0 on (lo, hi)
        m = 0.5 * (lo + hi)
        below: np.ndarray = ok & (hi > lo) & ((A * m + 2.0 * Bh) * m + C <= 0.0)
        return below

    i0, i1, i2 = neg(p0, p1), neg(p1, p2), neg(p2, p3)
    l0 = np.where(i0, p0, np.where(i1, p1, np.where(i2, p2, inf)))
    l1 = np.where(i2, p3, np.where(i1, p2, np.where(i0, p1, -inf)))
    t0 = np.maximum(np.minimum(t0, l0), wlo)
    t1 = np.minimum(np.maximum(t1, l1), whi)
    empty = ~(t0 <= t1)
    return np.where(empty, inf, t0), np.where(empty, -inf, t1)


_CHUNK = 16384  # pairs per vectorized block (keeps the temporaries in cache)


def _cast_analytic(D: np.ndarray, o: np.ndarray, c: _Cones, t_cap: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Exit parameter ``(N,)`` of each ray ``o + t D`` from the union of the cones (the camera
    ``o`` inside it), the exiting cone ``(N,)`` (-1: none) and the longest chain of intervals.

    Only the (ray, cone) pairs whose ray meets the cone's bounding sphere are intersected.  The
    ray leaves the union where the chain of overlapping intervals that starts at the camera
    (t = 0) ends: sorted by entry, the first interval that starts beyond the running maximum of
    the exits breaks it."""
    n = D.shape[0]
    S = c.r1.shape[0]
    centre = 0.5 * (c.a + c.b)
    rho = 0.5 * c.length + np.maximum(c.r1, c.r2) + 1e-5  # padded: the test below is float32
    v = centre - o
    L2 = np.einsum("si,si->s", v, v)
    # the ray meets the bounding sphere iff d.v >= sqrt(|v|^2 - rho^2) (any ray if o is inside)
    thr = np.where(L2 > rho * rho, np.sqrt(np.maximum(L2 - rho * rho, 0.0)), -np.inf)
    cand = (D.astype(np.float32) @ v.T.astype(np.float32)) >= thr.astype(np.float32)
    ray, cone = np.nonzero(cand)  # row-major: sorted by ray
    pc = _cone_origin_terms(o, c)
    M = D @ pc["W"].T  # (N, 3S)
    flat = ray * (3 * S) + cone
    t0p = np.empty(ray.size)
    t1p = np.empty(ray.size)
    for i in range(0, ray.size, _CHUNK):
        f = flat[i : i + _CHUNK]
        t0p[i : i + _CHUNK], t1p[i : i + _CHUNK] = _pair_intervals(
            M.take(f), M.take(f + S), M.take(f + 2 * S), pc, cone[i : i + _CHUNK], -1.0, t_cap
        )
    # pack each ray's intervals into a row of an (N, m) table
    counts = np.bincount(ray, minlength=n)
    m = max(int(counts.max()) if n else 1, 1)
    start = np.cumsum(counts) - counts
    slot = np.arange(ray.size) - start[ray]
    t0 = np.full((n, m), np.inf)
    t1 = np.full((n, m), -np.inf)
    kk = np.full((n, m), -1)
    t0[ray, slot] = t0p
    t1[ray, slot] = t1p
    kk[ray, slot] = cone
    # extend every chain from t = 0 with the intervals it reaches, until none grows
    end = np.zeros(n)
    k = np.full(n, -1)
    active = np.arange(n)
    a0, a1 = t0, t1
    steps = 0
    while active.size:
        steps += 1
        reach = np.where(a0 <= end[active, None], a1, -np.inf)
        j = np.argmax(reach, axis=1)
        r = reach[np.arange(active.size), j]
        grow = r > end[active]
        end[active[grow]] = r[grow]
        k[active[grow]] = kk[active[grow], j[grow]]
        active = active[grow]
        a0, a1 = t0[active], t1[active]
    return end, k, steps


def _cast_sphere(
    D: np.ndarray, o: np.ndarray, c: _Cones, t_cap: np.ndarray, max_steps: int, eps: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Sphere tracing of the union of ``c``; returns ``t``, a converged flag and the steps."""
    arr = _cone_arrays(c.a, c.b, c.r1, c.r2)
    n = D.shape[0]
    t = np.zeros(n)
    done = np.zeros(n, dtype=bool)
    active = np.arange(n)
    steps = 0
    for _ in range(max_steps):
        if active.size == 0:
            break
        steps += 1
        p = o + t[active, None] * D[active]
        sd = -_union_sd(p, arr)
        conv = sd < eps
        done[active[conv]] = True
        t[active] += np.maximum(sd, 0.0)
        gone = conv | (t[active] > t_cap[active])
        active = active[~gone]
    return t, done, steps


def _cone_normals(p: np.ndarray, c: _Cones, k: np.ndarray) -> np.ndarray:
    """Outward unit normals ``(N, 3)`` of round cone ``k[i]`` at its surface points ``p[i]``."""
    a, b, u = c.a[k], c.b[k], c.u[k]
    w = p - a
    y = np.einsum("ni,ni->n", w, u)
    radial = w - y[:, None] * u
    x = np.linalg.norm(radial, axis=1)
    sphi, cphi = c.sphi[k], c.cphi[k]
    ya = c.r1[k] * sphi
    yb = c.length[k] + c.r2[k] * sphi
    side = c.lateral[k] & (y > ya) & (y < yb) & (x > 0)
    na = w
    nb = p - b
    ns = sphi[:, None] * u + cphi[:, None] * radial / np.where(x > 0, x, 1.0)[:, None]
    n = np.where(side[:, None], ns, np.where((y >= yb)[:, None], nb, na))
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    normals: np.ndarray = n / np.where(nn > 0, nn, 1.0)
    return normals


def render_depth(
    airway: Airway,
    camera: PinholeCamera,
    pose: CameraPose,
    branches: Iterable[str] | None = None,
    max_steps: int = 96,
    eps: float = 2e-4,
    method: str = "analytic",
) -> DepthFrame:
    """Render the lumen seen from ``pose``: z-depth, hit mask and the shaded image, ``(H, W)``.

    ``branches`` restricts the lumen to those branches (as in :meth:`Airway.signed_distance`).
    ``method``: ``"analytic"`` (exact closed-form ray casting, default) or ``"sphere"`` (sphere
    tracing; ``max_steps`` and ``eps``, metres, apply to it only: a ray stops where the
    clearance is below ``eps``; one still running after ``max_steps`` is a hit at its current
    depth if that is ``<= far``).  A camera outside the lumen gives ``inside=False`` (no error).
    """
    if not isinstance(airway, Airway):
        raise ValueError(f"airway must be a cwbc.broncho.Airway, got {type(airway).__name__}")
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
    if not isinstance(pose, CameraPose):
        raise ValueError(f"pose must be a CameraPose, got {type(pose).__name__}")
    if method not in RENDER_METHODS:
        raise ValueError(f"method must be one of {RENDER_METHODS}, got {method!r}")
    max_steps = check_int(max_steps, "max_steps", 1)
    eps = check_range(eps, "eps", 0.0, lo_open=True, unit="m")
    H, W = camera.height, camera.width
    if branches is not None:
        branches = list(branches)
    inside = bool(airway.signed_distance(pose.position, branches) > 0)
    if not inside:
        return DepthFrame(
            _readonly(np.full((H, W), camera.near)),
            _readonly(np.ones((H, W), dtype=bool)),
            _readonly(np.zeros((H, W))),  # the image: black
            camera,
            pose,
            0,
            False,
        )
    cones = _select_cones(airway, branches, camera, pose)
    rc = camera.rays().reshape(-1, 3)
    D = rc @ pose.rotation.T  # world directions
    o = pose.position
    dz = rc[:, 2]
    t_far = camera.far / dz  # range of the far plane along each ray
    t_cap = float(t_far.max()) * 1.01 + 1e-3
    if method == "analytic":
        t, k, steps = _cast_analytic(D, o, cones, t_cap)
        hit = t <= t_far
    else:
        t, done, steps = _cast_sphere(D, o, cones, t_far, int(max_steps), float(eps))
        hit = t <= t_far
        k = None
    depth = np.where(hit, np.maximum(t * dz, camera.near), camera.far)
    return DepthFrame(
        depth=_readonly(depth.reshape(H, W)),
        hit=_readonly(hit.reshape(H, W)),
        shading=_Shading(o, D, t, hit, k, cones, camera),
        camera=camera,
        pose=pose,
        steps=int(steps),
        inside=True,
    )


@dataclass(frozen=True, eq=False)
class _Shading:
    """What the shaded image of one render is made from: the rays ``o + t D`` (``D (N, 3)``,
    ``t (N,)``), ``hit (N,)``, the exiting cone ``k (N,)`` of the analytic method (None: the
    sphere tracer, whose normals are central differences), the kept cones and the camera."""

    o: np.ndarray
    D: np.ndarray
    t: np.ndarray
    hit: np.ndarray
    k: np.ndarray | None
    cones: _Cones
    camera: PinholeCamera

    def __call__(self) -> np.ndarray:
        """Headlight at the lens, Lambert / range^2, auto-exposure, gamma: ``(H, W)``."""
        o, D, t, k, cones, camera = self.o, self.D, self.t, self.k, self.cones, self.camera
        intensity = np.zeros(camera.height * camera.width)
        hi = np.flatnonzero(self.hit)
        if hi.size:
            p = o + t[hi, None] * D[hi]
            if k is not None:
                kh = k[hi]
                nrm = _cone_normals(p, cones, np.maximum(kh, 0))  # outward of the cone = into the tissue
                cosi = np.where(kh >= 0, np.einsum("ni,ni->n", nrm, D[hi]), 1.0)  # -1: the lens on the wall
            else:
                arr = _cone_arrays(cones.a, cones.b, cones.r1, cones.r2)
                g = _sdf_grad(lambda q: -_union_sd(q, arr), p, 1e-5)  # into the lumen
                cosi = -np.einsum("ni,ni->n", g, D[hi])
            raw = np.clip(cosi, 0.0, 1.0) / np.maximum(t[hi], camera.near) ** 2
            ref = float(np.percentile(raw, _EXPOSURE_PERCENTILE))
            if ref > 0:
                intensity[hi] = np.clip(raw / ref, 0.0, 1.0) ** _GAMMA
        return _readonly(intensity.reshape(camera.height, camera.width))


def _sdf_grad(fn: Callable[[np.ndarray], np.ndarray], p: np.ndarray, h: float) -> np.ndarray:
    """Unit central-difference gradient of ``fn`` at ``p (N, 3)``."""
    g = np.empty_like(p)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        g[:, i] = fn(p + e) - fn(p - e)
    n = np.linalg.norm(g, axis=1, keepdims=True)
    return g / np.where(n > 0, n, 1.0)


def sdf_normals(
    airway: Airway, points: ArrayLike, branches: Iterable[str] | None = None, h: float = 1e-4
) -> np.ndarray:
    """Unit wall normals ``(..., 3)`` at ``points (..., 3)``: the normalized central-difference
    gradient (step ``h`` metres) of :meth:`Airway.signed_distance`, which points **into the
    lumen** (the distance grows away from the wall).  Zero where the gradient vanishes."""
    if not isinstance(airway, Airway):
        raise ValueError(f"airway must be a cwbc.broncho.Airway, got {type(airway).__name__}")
    h = check_range(h, "h", 0.0, lo_open=True, unit="m")
    p = _finite_array(points, "points", "(..., 3)")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    br = None if branches is None else list(branches)
    flat = p.reshape(-1, 3)
    return _sdf_grad(lambda q: airway.signed_distance(q, br), flat, float(h)).reshape(p.shape)
