"""The whole-body objective under the first-order model, as a quadratic form in the actuation
sequence (what MPPI evaluates its K samples with, and what its LQ guide minimizes).

Shapes: K samples, T horizon, nq actuation size, m backbone points.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import get_lapack_funcs

from ..geometry import ObstacleSet, SDFObstacle
from .costs import CostWeights, obstacle_penalty, tip_nullspace_projector
from .screening import linear_min_distance, point_gains

__all__ = ["LinearizedCost"]


class LinearizedCost:
    """The objective under the first-order model ``x_t = x0 + J (q_t - q0)``, as a quadratic form.

    With ``D_t = q_t - q0`` every tracking term is ``||a_t + A D_t||^2 = ||a_t||^2 +
    2 (A^T a_t) . D_t + D_t^T A^T A D_t``, so the tip and shape terms of all K T rollout
    steps need only the nq x nq matrix ``H = w_tip Jtip^T Jtip + (w_shape/m) J^T J``, a
    (T, nq) linear term and a constant; the smoothness term is expanded the same way.  The
    (K, T, 3m) predicted backbones are never formed (except for obstacles, whose distances
    need the points).  The whole objective (without obstacles) is ``U^T A U + l . U + c`` in
    the flattened sequence ``U (T nq,)`` with a block-tridiagonal ``A``; :meth:`minimizer`
    solves for its minimum.

    ``LinearizedCost(K, T, nq, m)`` preallocates the work arrays; :meth:`update` takes the
    Jacobian and references of the current control step; :meth:`__call__` evaluates K
    candidates.  Equal to :func:`cwbc.control.costs.horizon_cost` on the explicit rollout ``x0 + J D`` up to
    round-off.
    """

    def __init__(self, K: int, T: int, nq: int, m: int) -> None:
        self.K, self.T, self.nq, self.m = int(K), int(T), int(nq), int(m)
        self.n_segments = self.nq // 3
        self._UH = np.empty((K * T, nq))
        self._S = np.empty(K)
        self._tmpK = np.empty(K)
        self._A = np.empty((T * nq, T * nq))
        self._smooth_key: float | None = None
        self._ready = False

    def update(
        self,
        J: np.ndarray,
        x0: np.ndarray,
        q0: np.ndarray,
        tip_ref: np.ndarray,
        weights: CostWeights,
        shape_ref: np.ndarray | None = None,
        q_prev: np.ndarray | None = None,
        obstacles: ObstacleSet | SDFObstacle | None = None,
        q_rest: np.ndarray | None = None,
        posture_projector: np.ndarray | None = None,
    ) -> None:
        """Set the linearization point and references.

        J (3m, nq) rows point by point; x0 (m, 3) backbone at q0 (nq,); tip_ref (T, 3);
        shape_ref None (= x0), (m, 3) or (T, m, 3); q_prev (nq,) the applied actuation
        (defaults to q0); obstacles with batch shape () or (T,), or None; q_rest (nq,) the
        posture reference (default zeros); posture_projector (nq, nq), default the tip
        null-space projector of J.  Inputs are trusted (validated by the caller).
        """
        T, m, nq = self.T, self.m, self.nq
        w = weights
        self.weights = w
        self.J = J
        self.x0 = x0
        self.q0 = q0
        q_prev = q0 if q_prev is None else q_prev
        self.q_prev = q_prev
        q_rest = np.zeros(nq) if q_rest is None else q_rest
        self.q_rest = q_rest
        Jt = J[-3:]  # tip rows
        a_tip = x0[-1] - tip_ref  # (T, 3)
        ws = w.w_shape / m
        M = w.tip_matrix()
        MJt = Jt if M is None else M @ Jt  # tip metric (symmetric)
        Ma = a_tip if M is None else a_tip @ M
        JtMJt = Jt.T @ MJt
        # tracking terms in D = U - q0:  D^T H D + 2 g_t . D + c
        H = w.w_tip * JtMJt
        g = w.w_tip * (a_tip @ MJt)  # (T, nq)
        c = w.w_tip * float(np.einsum("ti,ti->", a_tip, Ma))
        if ws > 0:
            scale = w.point_scale(self.n_segments, m // self.n_segments)  # per-point multipliers or None
            Jw = J if scale is None else J * np.repeat(scale, 3)[:, None]  # on the rows of every point
            H = H + ws * (J.T @ Jw)
            if shape_ref is not None:
                a_sh = (x0 - shape_ref).reshape(T, 3 * m)  # (T, 3m)
                g = g + ws * (a_sh @ Jw)
                aw = a_sh if scale is None else a_sh * np.repeat(scale, 3)
                c += ws * float(np.einsum("ti,ti->", a_sh, aw))
        Ht = w.w_term * JtMJt
        gt = w.w_term * (a_tip[-1] @ MJt)
        c += w.w_term * float(a_tip[-1] @ Ma[-1])
        # the same in U:  U_t^T H U_t + l_t . U_t  (+ terminal, + smoothness)
        Hq = H @ q0
        lin = 2.0 * (g - Hq)  # (T, nq)
        c += T * float(q0 @ Hq) - 2.0 * float(np.einsum("ti,i->", g, q0))
        lin[-1] += 2.0 * (gt - Ht @ q0)
        c += float(q0 @ Ht @ q0) - 2.0 * float(gt @ q0)
        wu = w.w_u
        # smoothness: wu [2 sum_t |U_t|^2 - |U_{T-1}|^2 + |q_prev|^2 - 2 q_prev.U_0 - 2 sum_t U_t.U_{t-1}]
        lin[0] -= 2.0 * wu * q_prev
        c += wu * float(q_prev @ q_prev)
        eye = np.eye(nq)
        wp = w.w_posture if shape_ref is None else 0.0  # a shape reference fixes the redundancy
        H_run = H + 2.0 * wu * eye
        if wp > 0:
            # posture in the tip null space: wp sum_t |P (U_t - q_rest)|^2, P symmetric idempotent
            P = tip_nullspace_projector(Jt) if posture_projector is None else posture_projector
            Pr = P @ q_rest
            H_run = H_run + wp * (P.T @ P)
            lin -= 2.0 * wp * (P.T @ Pr)
            c += T * wp * float(Pr @ Pr)
        self.H_run = H_run  # every step
        self.H_last = Ht - wu * eye  # added on the last step
        self.lin = lin.reshape(-1)
        self.const = c
        self.w_u = wu
        self.obstacles: ObstacleSet | SDFObstacle | None = (
            None if obstacles is None or obstacles.is_empty or w.w_obs == 0 else obstacles
        )
        self._gains = None if self.obstacles is None else point_gains(J)
        self._ready = True

    def _assemble(self, out: np.ndarray) -> np.ndarray:
        """Write A (T nq, T nq) into ``out`` (C-contiguous) and return it."""
        T, nq = self.T, self.nq
        n = T * nq
        if self._smooth_key != self.w_u:
            off = np.eye(T, k=1) + np.eye(T, k=-1)
            self._smooth_off = np.kron(-self.w_u * off, np.eye(nq))
            self._smooth_key = self.w_u
        out[...] = self._smooth_off
        item = out.itemsize
        blocks = np.lib.stride_tricks.as_strided(
            out, shape=(T, nq, nq), strides=(nq * (n + 1) * item, n * item, item), writeable=True
        )
        blocks += self.H_run
        out[-nq:, -nq:] += self.H_last
        return out

    def hessian(self) -> np.ndarray:
        """The matrix A (T nq, T nq) of the quadratic ``U^T A U + l . U + c`` (no obstacles), a
        new array."""
        n = self.T * self.nq
        return self._assemble(np.empty((n, n)))

    def minimizer(
        self,
        center: np.ndarray,
        lo: np.ndarray | None = None,
        hi: np.ndarray | None = None,
        mu: float = 1e-9,
        iterations: int = 4,
    ) -> np.ndarray:
        """Minimum of the quadratic model (no obstacles) plus ``mu' ||U - center||^2``, (T, nq).

        ``mu' = mu * trace(A) / (T nq)`` only fixes directions the cost does not see (they stay
        at ``center``).  With bounds ``lo``, ``hi`` (T, nq) the box-constrained minimum is
        approached by a few projected-Newton (active-set) iterations: entries at a bound whose
        gradient points outward are fixed there and the others solved again; the result is
        always inside the box.
        """
        n = self.T * self.nq
        A = self._assemble(self._A)
        reg = mu * float(np.trace(A)) / n + 1e-300
        A.flat[:: n + 1] += reg
        b = reg * center.reshape(-1) - 0.5 * self.lin  # minimize x^T A x - 2 b^T x
        c, info = _potrf(A, lower=0, clean=1)
        if info != 0:  # not positive definite (only when the cost ignores some entries): lstsq
            y = np.linalg.lstsq(A, b, rcond=None)[0]
            if lo is not None and hi is not None:
                np.clip(y, lo.reshape(-1), hi.reshape(-1), out=y)
            return y.reshape(self.T, self.nq)
        y, _ = _potrs(c, b, lower=0)
        if lo is None or hi is None:
            return y.reshape(self.T, self.nq)
        lo = lo.reshape(-1)
        hi = hi.reshape(-1)
        x = y
        prev = None
        for _ in range(iterations):
            np.clip(x, lo, hi, out=x)
            g = A @ x - b  # half the gradient
            active = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
            if not active.any() or (prev is not None and np.array_equal(active, prev)):
                break
            prev = active
            free = ~active
            if not free.any():
                break
            rhs = b[free] - A[np.ix_(free, active)] @ x[active]
            x[free] = _spd_solve(A[np.ix_(free, free)], rhs)
        np.clip(x, lo, hi, out=x)
        return x.reshape(self.T, self.nq)

    def offset_costs(self, center: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Costs of the sequences ``center + delta_k`` (the same offset at every step) without
        forming them: ``S(c) + grad(c) . E delta + delta^T E^T A E delta`` with ``E = 1_T x I``,
        exact for the quadratic.  center (T, nq), delta (k, nq) -> (k,), obstacles ignored."""
        if not self._ready:
            raise RuntimeError("LinearizedCost.update must be called before evaluating")
        T, nq, wu = self.T, self.nq, self.w_u
        g = center
        Ag = g @ self.H_run  # (T, nq): A g block by block (A symmetric)
        Ag[-1] += g[-1] @ self.H_last
        if T > 1:
            Ag[1:] -= wu * g[:-1]
            Ag[:-1] -= wu * g[1:]
        lin = self.lin.reshape(T, nq)
        s0 = float(np.einsum("ti,ti->", g, Ag)) + float(np.einsum("ti,ti->", lin, g)) + self.const
        grad = (2.0 * Ag + lin).sum(axis=0)  # (nq,)
        M = T * self.H_run + self.H_last - (2.0 * (T - 1) * wu) * np.eye(nq)
        return s0 + delta @ grad + np.einsum("ki,ki->k", delta @ M, delta)

    def __call__(self, U: np.ndarray, groups: Sequence[int] = ()) -> np.ndarray:
        """Cost of candidates ``U (k, T, nq)`` (C-contiguous, k <= K) -> ``(k,)``: the quadratic
        (:meth:`quadratic`) plus the obstacle barrier (:meth:`obstacle_cost`, ``groups`` as
        there).  The returned array is a work buffer, overwritten by the next call."""
        S = self.quadratic(U)
        if self.obstacles is not None:
            S += self.obstacle_cost(U, groups)
        return S

    def quadratic(self, U: np.ndarray) -> np.ndarray:
        """The objective without the obstacle barrier for candidates ``U (k, T, nq)``
        (C-contiguous, k <= K) -> ``(k,)``, a work buffer overwritten by the next call."""
        if not self._ready:
            raise RuntimeError("LinearizedCost.update must be called before evaluating")
        T, nq = self.T, self.nq
        K = U.shape[0]
        if K > self.K:
            raise ValueError(f"at most {self.K} candidates per call (allocated), got {K}")
        S, tmp = self._S[:K], self._tmpK[:K]
        Uf = U.reshape(K, T * nq)
        UH = self._UH[: K * T]
        np.matmul(U.reshape(K * T, nq), self.H_run, out=UH)
        np.einsum("kf,kf->k", Uf, UH.reshape(K, T * nq), out=S)
        S += Uf @ self.lin
        UL = U[:, -1, :]
        np.einsum("ki,ki->k", UL @ self.H_last, UL, out=tmp)
        S += tmp
        if self.w_u > 0 and T > 1:
            np.einsum("kf,kf->k", Uf[:, nq:], Uf[:, :-nq], out=tmp)
            tmp *= -2.0 * self.w_u
            S += tmp
        S += self.const
        return S

    def backbones(self, U: np.ndarray) -> np.ndarray:
        """Predicted backbones ``x0 + J (U - q0)`` for actuations ``U (..., nq)`` -> ``(..., m, 3)``."""
        X = (U - self.q0) @ self.J.T
        X += self.x0.reshape(-1)
        return X.reshape(U.shape[:-1] + (self.m, 3))

    def _obstacles(self) -> ObstacleSet | SDFObstacle:
        if self.obstacles is None:
            raise RuntimeError("LinearizedCost has no obstacles (update(..., obstacles=...) with w_obs > 0)")
        return self.obstacles

    def candidate_points(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices of the backbone points that may come within the clearance.

        Every evaluated step ``q_t`` lies in the box ``[lo_t, hi_t]`` (each (T, nq); the
        elementwise range of the candidates), so under the linear model point i at step t lies
        within ``|J_i| h_t`` (interval arithmetic, per coordinate) of ``x0_i + J_i (c_t - q0)``,
        c_t and h_t the box centre and half-width.  Points whose ball stays farther than the
        clearance from the obstacles at every step cannot touch the barrier and are skipped:
        exact, not a heuristic.
        """
        T, m = self.T, self.m
        c = 0.5 * (lo + hi) - self.q0  # (T, nq)
        h = 0.5 * (hi - lo)  # (T, nq)
        centers = (self.x0.reshape(-1) + c @ self.J.T).reshape(T, m, 3)
        rad = np.sqrt(((h @ np.abs(self.J).T).reshape(T, m, 3) ** 2).sum(axis=-1))  # (T, m)
        d = self._obstacles()._signed_distance(centers)  # (T, m)
        return np.flatnonzero((d - rad <= self.weights.clearance + self.weights.clearance_margin).any(axis=0))

    def obstacle_cost(
        self, U: np.ndarray, groups: Sequence[int] = (), offsets: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """Barrier summed over the horizon for actuations ``U (k, T, nq)`` -> ``(k,)`` (``(k +
        n,)`` with ``offsets = (center (T, nq), delta (n, nq))``: n more sequences ``center +
        delta_i``, not formed; see :func:`~cwbc.control.screening.linear_min_distance`).

        The smallest distance of each step comes from :func:`~cwbc.control.screening.linear_min_distance`,
        which evaluates exact distances only where a bound around the candidates cannot rule out
        the barrier.  ``groups`` (indices into the k candidates) splits them into groups screened
        apart, e.g. samples around two different centres (MPPI's shifted plan and its guide),
        whose common box would be loose for both; the value does not depend on it.
        """
        thr = self.weights.clearance + self.weights.clearance_margin
        dmin = linear_min_distance(U, self.x0, self.J, self.q0, self._obstacles(), thr, self._gains, groups, offsets)
        return obstacle_penalty(dmin, self.weights).sum(axis=0)


_posv = get_lapack_funcs("posv", dtype=np.float64)
_potrf = get_lapack_funcs("potrf", dtype=np.float64)
_potrs = get_lapack_funcs("potrs", dtype=np.float64)


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for a symmetric positive (semi)definite A (least squares if singular)."""
    _, x, info = _posv(A, b, lower=0, overwrite_a=0, overwrite_b=0)
    if info != 0:
        x = np.linalg.lstsq(A, b, rcond=None)[0]
    return x
