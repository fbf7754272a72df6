"""The trained hybrid model evaluated in numpy, with its exact Jacobian by forward-mode
differentiation: fast enough for a controller that re-linearizes the model every step.

:class:`FastHybrid` computes exactly the maths of :class:`~cwbc.learn.hybrid.HybridModel` (the
same right-hand side, the same fixed-grid solver through :mod:`.grid`, the same float64
weights) without torch: one call is a few hundred small numpy operations instead of
thousands of torch module calls, and the Jacobian comes with the backbone in one pass.

Forward mode
------------
The state of the integration is a stack ``Y (B, 1 + T, D)``: row 0 is the ODE state ``z`` of
:mod:`.anode`, rows ``1..T`` its derivatives with respect to the ``T = nq`` actuation entries
(empty for a value-only evaluation).  The solver only adds and scales states, so it carries
the tangents along unchanged; the right-hand side returns the derivative of every row:

* nominal part ``[R e3, R U, 0]``: ``dR e3``, ``dR U + R dU`` (``U`` depends on the segment's
  actuation);
* residual MLP: every layer is one matrix product over all ``1 + T`` rows (the bias on row 0
  only); LeakyReLU is ``x * mask(x)``, so the tangents take row 0's mask; the output
  ``tanh(o) * scale`` scales the tangents by ``(1 - tanh(o)^2) * scale``;
* the step length ``h = l / (pps k)`` and the arc length input ``s`` depend on ``dL``:
  ``d(F h) = dF h + F dh``.

For one ``q`` the MLP's hidden layer is a ``(1 + nq) x 256 x 256`` product per evaluation,
about half the work of the ``1 + 2 nq`` central-difference batch, and the result is the exact
derivative of the discrete integration (as CasADi's of :mod:`.export`), not a finite
difference.

Interface: ``backbone(q (..., nq), pps) -> (..., m, 3)``, ``jacobian(q, pps) -> (..., 3m, nq)``,
``tip(q)``, and ``backbone_and_jacobian(q (nq,), pps) -> (x0 (m, 3), J (3m, nq))`` (the pair a
linearizing controller needs, from one integration).  Only ``length_batching="normalized"``
models (a step count independent of ``q``) are accepted, as for the CasADi export.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec
from .grid import integrate_unit_grid
from .hybrid import HybridModel

__all__ = ["FastHybrid"]


def _hat(u: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    out = np.zeros(u.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -u[..., 2], u[..., 1]
    out[..., 1, 0], out[..., 1, 2] = u[..., 2], -u[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -u[..., 1], u[..., 0]
    return out


class FastHybrid:
    """numpy evaluation of a trained :class:`HybridModel`, value and exact Jacobian.

    Parameters
    ----------
    model : HybridModel
        The trained model (only read: its weights are copied once, in float64).
    chunk : int
        Largest number of configurations integrated at once by :meth:`backbone` (memory bound).
    """

    def __init__(self, model: HybridModel, chunk: int = 4096) -> None:
        if not isinstance(model, HybridModel):
            raise ValueError(f"model must be a cwbc.learn.HybridModel, got {type(model).__name__}")
        cfg = model.config
        if cfg.length_batching != "normalized":
            raise ValueError(
                "FastHybrid needs a model with length_batching='normalized': with 'masked' the number of "
                "integration steps changes with q"
            )
        if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
            raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
        res = model.module.residual
        if res is None:  # pragma: no cover - a HybridModel always builds its residual
            raise ValueError("the model has no residual network")
        import torch

        self.model = model
        self.spec: RobotSpec = model.spec
        self.config = cfg
        self.points_per_segment = model.points_per_segment
        self.info = model.info
        self.chunk = int(chunk)
        module = model.module
        self._n_state = module.n_state
        self._n_in = module.n_in
        self._time_input = cfg.time_input
        self._slope = float(cfg.negative_slope)
        self._q_mid = module.q_mid.numpy().copy()
        self._q_half = module.q_half.numpy().copy()
        linears = [m for m in res.net if isinstance(m, torch.nn.Linear)]
        in_scale = res.in_scale.detach().double().numpy().reshape(-1)
        # (W x_scaled) = (W diag(in_scale)) x: the input scale is folded into the first layer
        self._W = [l.weight.detach().double().numpy().T.copy() for l in linears]
        self._W[0] = in_scale[:, None] * self._W[0]
        self._b = [l.bias.detach().double().numpy().copy() for l in linears]
        self._out_scale = res.out_scale.detach().double().numpy().reshape(-1).copy()
        self._k = {}  # (segment, pps) -> steps per point
        self._module = module

    @classmethod
    def load(cls, path: Any) -> FastHybrid:
        """:meth:`HybridModel.load` then wrap."""
        return cls(HybridModel.load(path))

    @property
    def nq(self) -> int:
        return self.spec.nq

    def _pps(self, pps: int | None) -> int:
        return self.points_per_segment if pps is None else check_points_per_segment(pps)

    # ------------------------------------------------------------------ core
    def _integrate(self, q: np.ndarray, pps: int, tangents: bool) -> np.ndarray:
        """q (B, nq) -> points stack (B, 1 + T, m, 3); T = nq with ``tangents`` else 0."""
        spec = self.spec
        B, nq = q.shape
        T = nq if tangents else 0
        C, D = 1 + T, self._n_state
        Y = np.zeros((B, C, D))
        Y[:, 0, 3:12] = np.eye(3).reshape(9)
        Y[:, 0, 12:] = (q - self._q_mid) / self._q_half
        if T:
            Y[:, 1 + np.arange(nq), 12 + np.arange(nq)] = 1.0 / self._q_half
        s0 = np.zeros(B)
        ds0 = np.zeros((B, T))
        W, b, slope, out_scale = self._W, self._b, self._slope, self._out_scale
        n_layers = len(W)
        time_input = self._time_input
        X = np.zeros((B, C, self._n_in))
        out = []
        for i, seg in enumerate(spec.segments):
            l = seg.l0 + q[:, 3 * i]
            ld = l * seg.d
            u = np.stack([-q[:, 3 * i + 2] / ld, q[:, 3 * i + 1] / ld, np.zeros(B)], axis=-1)
            U = _hat(u)[:, None]  # (B, 1, 3, 3)
            k = self._module.fixed_steps_per_point(i, pps)
            n = pps * k
            h = l / n
            dU = dh = None
            if T:
                dU = np.zeros((B, T, 3, 3))
                dU[:, 3 * i] = _hat(np.stack([-u[:, 0] / l, -u[:, 1] / l, np.zeros(B)], axis=-1))
                dU[:, 3 * i + 1] = _hat(np.stack([np.zeros(B), 1.0 / ld, np.zeros(B)], axis=-1))
                dU[:, 3 * i + 2] = _hat(np.stack([-1.0 / ld, np.zeros(B), np.zeros(B)], axis=-1))
                dh = np.zeros((B, T))
                dh[:, 3 * i] = 1.0 / n

            def rhs(
                tau: float,
                Y: np.ndarray,
                U: np.ndarray = U,
                dU: np.ndarray | None = dU,
                h: np.ndarray = h,
                dh: np.ndarray | None = dh,
                s0: np.ndarray = s0,
                ds0: np.ndarray = ds0,
            ) -> np.ndarray:
                Rall = Y[:, :, 3:12].reshape(B, C, 3, 3)
                N = np.zeros((B, C, D))
                N[:, :, 0:3] = Rall[:, :, :, 2]
                RU = Rall @ U
                if dU is not None:
                    RU[:, 1:] += Rall[:, :1] @ dU
                N[:, :, 3:12] = RU.reshape(B, C, 9)
                # residual MLP over all rows; input [z, s]
                X[:, :, :D] = Y
                if time_input:
                    X[:, 0, D] = s0 + h * tau
                    if dh is not None:
                        X[:, 1:, D] = ds0 + dh * tau
                P = (X.reshape(B * C, -1) @ W[0]).reshape(B, C, -1)
                P[:, 0] += b[0]
                for j in range(1, n_layers):
                    P *= np.where(P[:, :1] > 0, 1.0, slope)
                    P = (P.reshape(B * C, -1) @ W[j]).reshape(B, C, -1)
                    P[:, 0] += b[j]
                t = np.tanh(P[:, 0])
                G0 = N[:, 0] + t * out_scale  # (B, D) before the step length
                F = np.empty((B, C, D))
                F[:, 0] = G0 * h[:, None]
                if dh is not None:
                    F[:, 1:] = (N[:, 1:] + P[:, 1:] * ((1.0 - t * t) * out_scale)[:, None, :]) * h[:, None, None]
                    F[:, 1:] += G0[:, None, :] * dh[:, :, None]
                return F

            ys = integrate_unit_grid(self.config.solver, self.config.max_order, rhs, Y, n)
            for j in range(1, pps + 1):
                out.append(ys[j * k][:, :, :3])
            Y = ys[n]
            s0 = s0 + l
            if T:
                ds0 = ds0.copy()
                ds0[:, 3 * i] += 1.0
        return np.stack(out, axis=2)  # (B, C, m, 3)

    # ------------------------------------------------------------------ interface
    def backbone(self, q: ArrayLike, points_per_segment: int | None = None) -> np.ndarray:
        """Backbone points ``(..., m, 3)`` (metres) for actuation ``q (..., nq)``, the same numbers
        as :meth:`HybridModel.backbone`.  Limits are not enforced."""
        pps = self._pps(points_per_segment)
        q = self.spec.validate_q(q)
        flat = q.reshape(-1, self.nq)
        m = self.spec.n_segments * pps
        out = np.empty((flat.shape[0], m, 3))
        for a in range(0, flat.shape[0], self.chunk):
            b = min(a + self.chunk, flat.shape[0])
            out[a:b] = self._integrate(flat[a:b], pps, tangents=False)[:, 0]
        return out.reshape(q.shape[:-1] + (m, 3))

    def tip(self, q: ArrayLike) -> np.ndarray:
        """Tip position ``(..., 3)``."""
        return self.backbone(q, 1)[..., -1, :]

    def jacobian(self, q: ArrayLike, points_per_segment: int | None = None) -> np.ndarray:
        """Exact Jacobian ``(..., 3m, nq)`` of :meth:`backbone`, rows point by point."""
        return self._value_and_jacobian(q, points_per_segment)[1]

    def backbone_and_jacobian(
        self, q: ArrayLike, points_per_segment: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Backbone ``x0 (..., m, 3)`` and exact Jacobian ``J (..., 3m, nq)`` from one integration."""
        return self._value_and_jacobian(q, points_per_segment)

    def _value_and_jacobian(self, q: ArrayLike, points_per_segment: int | None) -> tuple[np.ndarray, np.ndarray]:
        pps = self._pps(points_per_segment)
        q = self.spec.validate_q(q)
        nq, m = self.nq, self.spec.n_segments * pps
        flat = q.reshape(-1, nq)
        x = np.empty((flat.shape[0], m, 3))
        J = np.empty((flat.shape[0], 3 * m, nq))
        step = max(1, self.chunk // (1 + nq))
        for a in range(0, flat.shape[0], step):
            b = min(a + step, flat.shape[0])
            pts = self._integrate(flat[a:b], pps, tangents=True)  # (B, 1 + nq, m, 3)
            x[a:b] = pts[:, 0]
            J[a:b] = np.swapaxes(pts[:, 1:].reshape(b - a, nq, 3 * m), -1, -2)
        return x.reshape(q.shape[:-1] + (m, 3)), J.reshape(q.shape[:-1] + (3 * m, nq))
