"""Screened obstacle distances of the first-order rollout (what MPPI's barrier evaluates on its K
samples): :func:`linear_min_distance` returns, per step and candidate, the smallest signed distance
over the backbone points wherever it can matter for a barrier below a threshold, evaluating exact
distances only where cheap bounds cannot rule the barrier out.

Shapes: k candidates, T horizon, nq actuation size, m backbone points.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry import ObstacleSet, SDFObstacle

__all__ = ["SCREEN_SLACK", "linear_min_distance", "point_gains"]

#: Slack (m) of the screening in :func:`linear_min_distance`: a pair is skipped only when its
#: distance provably exceeds the barrier's threshold by more than this, far above the rounding
#: of the distances (~1e-17 m) and far below any clearance that matters.
SCREEN_SLACK = 1e-9


def point_gains(J: np.ndarray) -> np.ndarray:
    """Spectral norms ``||J_i||_2`` of the point blocks of ``J (3m, nq)`` -> ``(m,)``: the most a
    point moves per metre of actuation change, ``|J_i v| <= ||J_i||_2 |v|``."""
    J3 = J.reshape(-1, 3, J.shape[1])
    G = J3 @ J3.transpose(0, 2, 1)  # (m, 3, 3)
    return np.sqrt(np.maximum(np.linalg.eigvalsh(G)[:, -1], 0.0))


def linear_min_distance(
    U: np.ndarray,
    x0: np.ndarray,
    J: np.ndarray,
    q0: np.ndarray,
    obstacles: ObstacleSet | SDFObstacle,
    threshold: float,
    gains: np.ndarray | None = None,
    groups: Sequence[int] = (),
    offsets: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Smallest signed distance over the backbone points at every step of candidates ``U (k, T,
    nq)`` (and of ``offsets``, see below) under the first-order model ``x_i = x0_i + J_i (u - q0)``, where it matters for a
    barrier that acts below ``threshold``: ``(T, k)``, exact wherever the true value is at most
    ``threshold + SCREEN_SLACK``, and a value above ``threshold`` (``+inf`` for a step with no
    point near) elsewhere, so ``obstacle_penalty`` of it is the barrier of the true distances.

    x0 (m, 3) backbone at q0 (nq,); J (3m, nq) point by point; obstacles: an ObstacleSet (batch
    shape () or (T,)) or an SDFObstacle (its points are passed as ``(T, n, 3)``, the horizon
    first); gains (m,): :func:`point_gains` of J (computed when None); groups: indices that split
    the candidates into groups sampled around different centres (e.g. MPPI's shifted plan and
    its guide), screened apart; the value does not depend on them.  offsets: ``(center (T, nq),
    delta (n, nq))``, n more candidates ``center + delta_k`` (one offset for the whole horizon,
    like MPPI's guide group) appended after U's as one more group, without forming them; the
    result is then ``(T, k + n)``.

    Screening (exact, no heuristic): the obstacle distance ``d_0`` is evaluated once per step at
    the backbone of ``c0_t``, the centre of the box of the largest group.  Point i of a candidate
    of a group with box centre ``c_t`` lies within ``|J_i (c_t - c0_t)| + g_i e_kt`` of that
    backbone point (``g_i = ||J_i||_2``, ``e_kt = |U_kt - c_t|``), so its distance is at least
    ``d_0 - L (|J_i (c_t - c0_t)| + g_i e_kt)`` (L = 1 for spheres and capsules,
    ``obstacles.lipschitz`` for a field; a field with a ``clear_radius`` gives the reach itself,
    e.g. a grid of a known Lipschitz field adds an interpolation slack instead of a factor,
    :meth:`cwbc.geometry.GridSDF.clear_radius`).  Exact distances are evaluated only for the (step,
    candidate) rows and (point, obstacle) pairs this bound cannot clear, with one batched product
    ``(T, 3 pairs, nq) x (T, nq, rows)`` per group and one call of the field for all groups.
    """
    k1, T, nq = U.shape
    m = x0.shape[0]
    J3 = J.reshape(m, 3, nq)
    if gains is None:
        gains = point_gains(J)
    edges = [0, *sorted({int(g) for g in groups if 0 < int(g) < k1}), k1]
    parts: list[_Group] = [_Rows(U, a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]
    if offsets is not None:
        parts.append(_Offsets(offsets[0], offsets[1], k1))
    k = k1 + (0 if offsets is None else offsets[1].shape[0])
    dmin = np.full((T, k), np.inf)
    if not parts:
        return dmin
    c0 = max(parts, key=lambda grp: grp.n).c
    oset = obstacles if isinstance(obstacles, ObstacleSet) else None
    centers = (x0.reshape(-1) + (c0 - q0) @ J.T).reshape(T, m, 3)
    if oset is not None:
        dc = oset._distances(centers)  # (T, m, n_obstacles)
        g0 = dc - (threshold + SCREEN_SLACK)  # the reach at which a pair can reach the threshold (L = 1)
    else:
        dc = obstacles._signed_distance(centers)[..., None]  # (T, m, 1)
        drop = dc - (threshold + SCREEN_SLACK)
        radius = getattr(obstacles, "clear_radius", None)
        if radius is None:
            g0 = drop / float(getattr(obstacles, "lipschitz", 1.0))
        else:
            g0 = np.asarray(radius(centers, drop[..., 0]), dtype=float)[..., None]
    n_obs = dc.shape[-1]
    moving = (gains > 0)[:, None]
    base = x0 - J3 @ q0  # (m, 3): x0_i - J_i q0
    steps = np.arange(T)[:, None]
    # a field placed in a frame per step (``frames = (P (T, 3), R (T, 3, 3))``: its distance at
    # x is ``fn(P_t + R_t x)``) or a static one is looked up on the flat list of the entries
    # the bound cannot clear; the frames are folded into the product (the points come out in
    # the field's frame) and a grid gets them coordinate-major, as it computes
    sdf = None if isinstance(obstacles, ObstacleSet) else obstacles
    frames = None if sdf is None else getattr(sdf, "frames", None)
    flat = oset is None and (frames is not None or tuple(obstacles.batch_shape) == ())
    # (first row, rows, (pairs, R), entries (None: all), their points) of every group, for one call
    fields: list[tuple[int, np.ndarray | None, tuple[int, int], np.ndarray | None, np.ndarray]] = []
    for grp in parts:
        shift = ((grp.c - c0) @ J.T).reshape(T, m, 3)
        g = g0 - np.sqrt(np.einsum("tmi,tmi->tm", shift, shift))[..., None]
        # r_tij: the smallest e at which pair (i, j) can reach the threshold; a point the
        # actuation does not move (gain 0) is needed by every row or by none
        r = np.divide(g, gains[:, None], out=np.where(g > 0, np.inf, -np.inf), where=moving).reshape(T, -1)
        r_min = r.min(axis=1)
        if np.all(grp.e_box < r_min):  # the whole box is clear
            continue
        e = grp.distances()  # (T, rows of the group)
        flag = e >= r_min[:, None]  # rows the bound cannot clear
        n_rows = np.count_nonzero(flag, axis=1)
        if not n_rows.any():
            continue
        emax = np.where(n_rows > 0, e.max(axis=1), -np.inf)
        pair = _padded_nonzero(r <= emax[:, None])  # (T, pairs): the pairs some flagged row needs
        pts, obj = pair // n_obs, pair % n_obs
        n_pairs = pair.shape[1]
        # few rows: only those (a padded row repeats a real one: the same value, written twice)
        rows = _padded_nonzero(flag) if 2 * int(n_rows.max()) <= grp.n else None
        off = base[pts] if oset is None else base[pts] - _anchors(oset, obj)  # (T, pairs, 3)
        Jp = J3[pts]  # (T, pairs, 3, nq)
        if frames is not None:  # rows and offsets in the field's frame
            Jp = np.einsum("tij,tpjq->tpiq", frames[1], Jp)
            off = frames[0][:, None, :] + np.einsum("tij,tpj->tpi", frames[1], off)
        P = grp.points(Jp.reshape(T, 3 * n_pairs, nq), off.reshape(T, 3 * n_pairs), rows)
        P = P.reshape(T, n_pairs, 3, -1)  # (T, pairs, 3, rows): the points, minus the anchors
        if oset is not None:
            _write_min(dmin, grp.a, rows, _pair_distances(oset, P, obj).min(axis=1))
            continue
        # a field: only the (pair, row) entries the bound cannot clear (field calls are the
        # expensive part): their flat list, or at most ``take`` per step padded with a real entry
        # for a field that takes the horizon first
        R = P.shape[3]
        er = e if rows is None else e[steps, rows]  # (T, R)
        need = r[steps, pair][:, :, None] <= er[:, None, :]  # (T, pairs, R)
        if flat and 2 * np.count_nonzero(need) > need.size:  # most entries: all, without gathers
            fields.append((grp.a, rows, (n_pairs, R), None, P.transpose(0, 1, 3, 2).reshape(-1, 3)))
            continue
        if flat:
            ent = np.flatnonzero(need)  # (T, pairs, R) entries
            t_i, rest = np.divmod(ent, n_pairs * R)
            p_i, r_i = np.divmod(rest, R)
            fields.append((grp.a, rows, (n_pairs, R), ent, P[t_i, p_i, :, r_i]))  # (n, 3)
            continue
        take = _padded_nonzero(need.reshape(T, -1))  # (T, n): flat (pair, row) entries
        fields.append((grp.a, rows, (n_pairs, R), take, P[steps, take // R, :, take % R]))  # (T, n, 3)
    if fields:
        assert sdf is not None  # fields are only gathered for a field
        d = _field_values(sdf, frames, flat, [f[4] for f in fields])
        at = 0
        for a, g_rows, (g_pairs, g_R), g_ent, pts_f in fields:
            n = pts_f.shape[0 if flat else 1]
            if g_ent is None:  # every entry
                D = d[at : at + n].reshape(T, g_pairs * g_R)
            else:
                D = np.full((T, g_pairs * g_R), np.inf)
                if flat:
                    D.reshape(-1)[g_ent] = d[at : at + n]
                else:
                    D[steps, g_ent] = d[:, at : at + n]  # a padded entry repeats a real one
            _write_min(dmin, a, g_rows, D.reshape(T, g_pairs, g_R).min(axis=1))
            at += n
    return dmin


def _field_values(obstacles: SDFObstacle, frames: object, flat: bool, points: list[np.ndarray]) -> np.ndarray:
    """One call of the field on the points of every group: ``(n, 3)`` each when ``flat`` (in the
    field's frame when it has ``frames``: its ``fn`` directly, coordinate-major where it takes
    that, :meth:`cwbc.geometry.GridSDF.at_columns`), else ``(T, n, 3)`` each, horizon first."""
    if not flat:
        return obstacles._signed_distance(np.concatenate(points, axis=1))
    p = np.concatenate(points, axis=0)  # (n, 3)
    if frames is None:
        return obstacles._signed_distance(p)
    fn = obstacles.fn
    if hasattr(fn, "at_columns"):
        return np.asarray(fn.at_columns(p.T))
    return np.asarray(fn(p), dtype=float).reshape(p.shape[0])


class _Group:
    """Candidates screened together: ``n`` of them from column ``a``, the centre ``c (T, nq)`` of
    their box and ``e_box (T,)``, the largest distance of a candidate from it per step."""

    a: int
    n: int
    c: np.ndarray
    e_box: np.ndarray

    def distances(self) -> np.ndarray:
        """``|U_kt - c_t|`` of every candidate, ``(T, n)``."""
        raise NotImplementedError

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """``Jc (T, 3 pairs, nq)`` times the actuations of the rows ``(T, R)`` (None: all), plus
        ``off (T, 3 pairs)``: ``(T, 3 pairs, rows)``, one product with the offset as one more
        column of Jc."""
        raise NotImplementedError


def _augmented(Jc: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``[Jc, off]``: ``(T, 3 pairs, nq + 1)``."""
    return np.concatenate([Jc, off[..., None]], axis=2)


class _Rows(_Group):
    """Sequences ``U[a:b] (n, T, nq)``."""

    def __init__(self, U: np.ndarray, a: int, b: int) -> None:
        self.U, self.a, self.n = U[a:b], a, b - a
        lo, hi = self.U.min(axis=0), self.U.max(axis=0)  # (T, nq)
        hi -= lo
        self.c = lo + 0.5 * hi
        self.e_box = 0.5 * np.sqrt(np.einsum("ti,ti->t", hi, hi))

    def distances(self) -> np.ndarray:
        D = self.U - self.c
        D *= D
        nq = D.shape[2]
        return np.sqrt(D.reshape(-1, nq) @ np.ones(nq)).reshape(self.n, -1).T

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        T, nq = Jc.shape[0], Jc.shape[2]
        n = self.n if rows is None else rows.shape[1]
        Ut = np.empty((T, nq + 1, n))  # the actuations of the rows and a row of ones
        if rows is None:
            Ut[:, :nq] = self.U.transpose(1, 2, 0)
        else:
            Ut[:, :nq] = self.U[rows, np.arange(T)[:, None]].transpose(0, 2, 1)
        Ut[:, nq] = 1.0
        return np.matmul(_augmented(Jc, off), Ut)


class _Offsets(_Group):
    """Sequences ``center + delta_k`` (``center (T, nq)``, ``delta (n, nq)``: one offset for the
    whole horizon), never formed."""

    def __init__(self, center: np.ndarray, delta: np.ndarray, a: int) -> None:
        self.center, self.delta, self.a, self.n = center, delta, a, delta.shape[0]
        lo, hi = delta.min(axis=0), delta.max(axis=0)
        self.mid = 0.5 * (lo + hi)
        self.c = center + self.mid
        hi -= lo
        self.e_box = np.full(center.shape[0], 0.5 * float(np.sqrt(hi @ hi)))

    def distances(self) -> np.ndarray:
        D = self.delta - self.mid
        e = np.sqrt(np.einsum("ki,ki->k", D, D))
        return np.broadcast_to(e, (self.center.shape[0], self.n))

    def points(self, Jc: np.ndarray, off: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        off = off + np.matmul(Jc, self.center[:, :, None])[..., 0]  # the centre's part, (T, 3 pairs)
        nq = Jc.shape[2]
        if rows is None:
            D = np.empty((nq + 1, self.n))  # the offsets and a row of ones, the same at every step
            D[:nq] = self.delta.T
        else:
            D = np.empty((Jc.shape[0], nq + 1, rows.shape[1]))
            D[:, :nq] = self.delta[rows].transpose(0, 2, 1)
        D[..., nq, :] = 1.0
        return np.matmul(_augmented(Jc, off), D)


def _write_min(dmin: np.ndarray, a: int, rows: np.ndarray | None, dr: np.ndarray) -> None:
    """Store a group's smallest distances ``dr (T, rows)`` into ``dmin (T, k)`` from column a
    (``rows (T, R)``: the columns of a gathered group, relative to a; None: every column)."""
    if rows is None:
        dmin[:, a : a + dr.shape[1]] = dr
    else:
        dmin[np.arange(dmin.shape[0])[:, None], a + rows] = dr


def _padded_nonzero(mask: np.ndarray) -> np.ndarray:
    """Column indices of the True entries of each row of ``mask (T, n)`` (some True somewhere),
    ``(T, max count)``; a row with fewer repeats its first index (index 0 for an empty row)."""
    tt, ff = np.nonzero(mask)
    T = mask.shape[0]
    counts = np.bincount(tt, minlength=T)
    starts = np.cumsum(counts) - counts
    out = np.zeros((T, int(counts.max())), dtype=np.intp)
    has = counts > 0
    out[has] = ff[starts[has]][:, None]
    out[tt, np.arange(tt.size) - starts[tt]] = ff
    return out


def _anchors(obs: ObstacleSet, obj: np.ndarray) -> np.ndarray:
    """The point each pair's distance is measured from, ``(T, pairs, 3)``: the sphere's centre,
    or the capsule's end a (spheres first, then capsules, as ``obj (T, pairs)`` counts them)."""
    T = obj.shape[0]
    steps = np.arange(T)[:, None]
    centres = np.broadcast_to(obs.sphere_centers, (T, obs.n_spheres, 3))
    if obs.n_capsules == 0:
        return centres[steps, obj]
    a = np.broadcast_to(obs.capsule_a, (T, obs.n_capsules, 3))
    return np.concatenate([centres, a], axis=1)[steps, obj]


def _pair_distances(obs: ObstacleSet, P: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Signed distances ``(T, pairs, rows)`` to the obstacles ``obj (T, pairs)`` of the set
    (spheres first, then capsules) from ``P (T, pairs, 3, rows)``, each point minus its pair's
    anchor (:func:`_anchors`); ``(T, 1, rows)``, already their minimum over the pairs, for spheres
    of one radius.  P is overwritten."""
    T = P.shape[0]
    steps = np.arange(T)[:, None]
    ks, kc = obs.n_spheres, obs.n_capsules
    if kc == 0:  # spheres: |x - c| - r
        sq = np.einsum("tpir,tpir->tpr", P, P)
        if np.all(obs.sphere_radii == obs.sphere_radii[0]):  # one radius: the root after the minimum
            d = np.sqrt(sq.min(axis=1, keepdims=True))
            d -= obs.sphere_radii[0]
            return d
        np.sqrt(sq, out=sq)
        sq -= obs.sphere_radii[obj][..., None]
        return sq
    # spheres as degenerate capsules (a = b = centre): |x - a - s (b - a)| - r, s clipped to [0, 1]
    AB = np.concatenate([np.zeros((T, ks, 3)), np.broadcast_to(obs._ab, (T, kc, 3))], axis=1)[steps, obj]
    inv = np.concatenate([np.zeros((T, ks)), np.broadcast_to(obs._inv_L2, (T, kc))], axis=1)[steps, obj]
    rad = np.concatenate([obs.sphere_radii, obs.capsule_radii])[obj]  # (T, pairs)
    s = np.einsum("tpir,tpi->tpr", P, AB) * inv[..., None]
    np.clip(s, 0.0, 1.0, out=s)
    P -= AB[..., None] * s[:, :, None, :]
    return np.sqrt(np.einsum("tpir,tpir->tpr", P, P)) - rad[..., None]
