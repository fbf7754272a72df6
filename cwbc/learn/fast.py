"""The trained hybrid model without torch, with its Jacobian by forward-mode differentiation:
fast enough for a controller that re-linearizes the model every control period.

:class:`FastHybrid` computes the maths of :class:`~cwbc.learn.hybrid.HybridModel` (the same
right-hand side, the same fixed-grid solver steps through :mod:`.grid`, the same float64
weights): backbones agree with the torch model to round-off (~1e-16 m).  Two backends:

* ``"c"``: the whole integration in one call of the compiled kernel of :mod:`.kernel` (built
  once per machine with the system C compiler).  For a linearization at one ``q`` this is
  ~25x cheaper than the torch model's ``1 + 2 nq`` central-difference batch (see
  docs/results/learned-residual.md, "Planning speed").
* ``"numpy"``: the reference implementation in this module (no compiler needed; several times
  slower than the kernel: ~20 array operations per right-hand side, ~70 right-hand sides).

Forward mode
------------
The integration state is a stack ``Y (B, 1 + T, D)``: row 0 is the ODE state ``z`` of
:mod:`.anode`, rows ``1..T`` its derivatives with respect to the ``T = nq`` actuation entries
(none for a value-only evaluation).  The solver only adds and scales states, so it carries the
tangents along unchanged; the right-hand side returns the derivative of every row:

* nominal part ``[R e3, R U, 0]``: ``dR e3``, ``dR U + R dU`` (``U`` depends on the segment's
  actuation);
* residual MLP: every layer is one matrix product over all ``1 + T`` rows (the bias on row 0
  only); LeakyReLU is ``x * mask(x)``, so the tangents take row 0's mask; the output
  ``tanh(o) * scale`` scales the tangents by ``(1 - tanh(o)^2) * scale``;
* the step length ``h = l / (pps k)`` and the arc-length input ``s`` depend on ``dL``:
  ``d(F h) = dF h + F dh``.

The result is the exact derivative of the discrete integration (what CasADi computes for the
export of :mod:`.export`), not a finite difference.  For one ``q`` the MLP's hidden layer is a
``(1 + nq) x 256 x 256`` product per right-hand side, about half the work of the
``1 + 2 nq`` central-difference batch.  The kernel may run the tangent rows' products in
float32 (``jacobian_precision``, default): the Jacobian then has a relative error ~1e-7 (the
central differences MPPI takes from the torch model are ~1e-4 off the exact derivative), the
backbone stays float64.

Interface (as :class:`HybridModel`): ``backbone(q (..., nq), pps) -> (..., m, 3)``,
``jacobian(q, pps) -> (..., 3m, nq)``, ``tip(q)``, ``spec``, ``points_per_segment``; and
``backbone_and_jacobian(q (..., nq), pps) -> (x (..., m, 3), J (..., 3m, nq))``, the pair a
linearizing controller needs, from one integration.  Only ``length_batching="normalized"``
models (a step count independent of ``q``) are accepted, as for the CasADi export.
"""

from __future__ import annotations

import ctypes
import os
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec
from .grid import integrate_unit_grid
from .hybrid import HybridModel, load_cached
from .kernel import SOLVER_IDS, load_kernel, pack_weights

__all__ = ["FastHybrid", "BACKENDS", "JACOBIAN_PRECISIONS", "load_fast"]

#: ``"c"``: the compiled kernel of :mod:`.kernel`; ``"numpy"``: the reference implementation
#: here; ``"auto"``: the kernel when a C compiler is available, else numpy
BACKENDS = ("auto", "c", "numpy")
JACOBIAN_PRECISIONS = ("float32", "float64")


def _hat(u: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    out = np.zeros(u.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -u[..., 2], u[..., 1]
    out[..., 1, 0], out[..., 1, 2] = u[..., 2], -u[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -u[..., 1], u[..., 0]
    return out


class FastHybrid:
    """A trained :class:`HybridModel` evaluated by the C kernel (or numpy), with its
    forward-mode Jacobian.

    Parameters
    ----------
    model : HybridModel
        The trained model (only read: its weights are copied once, in float64 and, for the
        kernel's float32 tangents, float32).
    chunk : int
        Largest number of configurations integrated at once by :meth:`backbone` (memory bound).
    backend : "auto" | "c" | "numpy"
        See :data:`BACKENDS`; ``"c"`` raises ``RuntimeError`` when the kernel cannot be built.
    jacobian_precision : "float32" | "float64"
        Precision of the kernel's matrix products on the tangent rows (the Jacobian; the
        backbone itself is always float64).  float32 halves the cost of the Jacobian, at a
        relative error of ~1e-6 of its entries; the numpy backend always uses float64.
    """

    def __init__(
        self, model: HybridModel, chunk: int = 4096, backend: str = "auto", jacobian_precision: str = "float32"
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if jacobian_precision not in JACOBIAN_PRECISIONS:
            raise ValueError(f"jacobian_precision must be one of {JACOBIAN_PRECISIONS}, got {jacobian_precision!r}")
        self.jacobian_precision = jacobian_precision
        self._requested_backend = backend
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
        self._module = module
        self._kernel = None if backend == "numpy" else load_kernel()
        if backend == "c" and self._kernel is None:
            raise RuntimeError("backend='c' needs a C compiler to build the FastHybrid kernel (set CC or install gcc)")
        self.backend = "numpy" if self._kernel is None else "c"
        self.float32_weights = False  # set by _pack_kernel_args
        if self._kernel is not None:
            self._pack_kernel_args()

    def _pack_kernel_args(self) -> None:
        """Weights in the kernel's packed layout and every constant argument, converted once."""
        from torchdiffeq._impl.fixed_adams import _BASHFORTH_DIVISOR, _MOULTON_DIVISOR

        W_packed, kin, npw = [], [], []
        k_in = self._n_in
        biases = []
        for W, b in zip(self._W, self._b):
            Wr = np.zeros((k_in, W.shape[1]))
            Wr[: W.shape[0]] = W  # rows of the previous layer's padding are zero
            Wp, npad = pack_weights(Wr)
            W_packed.append(Wp)
            bp = np.zeros(npad)
            bp[: b.shape[0]] = b
            biases.append(bp)
            kin.append(k_in)
            npw.append(npad)
            k_in = npad
        mo = self.config.max_order
        bash = np.zeros((mo + 1, mo + 1))
        moul = np.zeros((mo + 1, mo + 1))
        for o in range(1, mo + 1):
            if o < mo:
                bash[o, :o] = _BASHFORTH_DIVISOR[o].numpy()
            moul[o, :o] = _MOULTON_DIVISOR[o].numpy()
        spec = self.spec
        self._kargs_arrays: dict[str, np.ndarray] = {
            "l0": np.array([s.l0 for s in spec.segments], dtype=np.float64),
            "d": np.array([s.d for s in spec.segments], dtype=np.float64),
            "q_mid": np.ascontiguousarray(self._q_mid, dtype=np.float64),
            "q_half": np.ascontiguousarray(self._q_half, dtype=np.float64),
            "kin": np.array(kin, dtype=np.int32),
            "npw": np.array(npw, dtype=np.int32),
            "W": np.concatenate(W_packed),
            "woff": np.cumsum([0] + [w.size for w in W_packed[:-1]]).astype(np.int64),
            "bias": np.concatenate(biases),
            "boff": np.cumsum([0] + [b.size for b in biases[:-1]]).astype(np.int64),
            "Wf": np.concatenate(W_packed).astype(np.float32),
            "out_scale": np.ascontiguousarray(self._out_scale, dtype=np.float64),
            "bash": bash,
            "moul": moul,
        }
        a = self._kargs_arrays
        # weights trained in float32 are float32 numbers: the kernel's value row may then read
        # the float32 copy (half the memory traffic) and stay exact
        # (per layer: the first holds the input scale, which is not a float32 number)
        exact = [np.array_equal(w.astype(np.float32).astype(np.float64), w) for w in W_packed]
        a["f32_exact"] = np.array(exact, dtype=np.int32)
        self.float32_weights = bool(all(exact[1:]) if len(exact) > 1 else exact[0])
        ptr = ctypes.c_void_p
        self._kargs_head = (ptr(a["l0"].ctypes.data), ptr(a["d"].ctypes.data))
        self._kargs_mid = (
            ptr(a["q_mid"].ctypes.data),
            ptr(a["q_half"].ctypes.data),
            ctypes.c_int(int(self._time_input)),
            ctypes.c_int(len(W_packed)),
            ptr(a["kin"].ctypes.data),
            ptr(a["npw"].ctypes.data),
            ptr(a["W"].ctypes.data),
            ptr(a["woff"].ctypes.data),
            ptr(a["bias"].ctypes.data),
            ptr(a["boff"].ctypes.data),
            ptr(a["Wf"].ctypes.data) if self.jacobian_precision == "float32" else ptr(None),
            ptr(a["f32_exact"].ctypes.data),
            ptr(a["out_scale"].ctypes.data),
            ctypes.c_double(self._slope),
            ctypes.c_int(SOLVER_IDS[self.config.solver]),
            ctypes.c_int(mo),
            ptr(bash.ctypes.data),
            ptr(moul.ctypes.data),
        )
        self._ksteps: dict[int, np.ndarray] = {}

    def _integrate_c(self, q: np.ndarray, pps: int, tangents: bool) -> np.ndarray:
        """The kernel's version of :meth:`_integrate_numpy` (same arguments and result)."""
        B, nq = q.shape
        C = 1 + (nq if tangents else 0)
        nseg = self.spec.n_segments
        ks = self._ksteps.get(pps)
        if ks is None:
            ks = np.array([self._module.fixed_steps_per_point(i, pps) for i in range(nseg)], dtype=np.int32)
            self._ksteps[pps] = ks
        q = np.ascontiguousarray(q, dtype=np.float64)
        pts = np.empty((B, C, nseg * pps, 3))
        ptr = ctypes.c_void_p
        rc = self._kernel.cwbc_hybrid_eval(  # type: ignore[union-attr]  # set when backend == "c"
            ctypes.c_int(B),
            ctypes.c_int(nq),
            ctypes.c_int(nseg),
            ctypes.c_int(pps),
            ctypes.c_int(int(tangents)),
            ptr(q.ctypes.data),
            *self._kargs_head,
            ptr(ks.ctypes.data),
            *self._kargs_mid,
            ptr(pts.ctypes.data),
        )
        if rc != 0:
            raise MemoryError(f"FastHybrid kernel: out of memory for a batch of {B} configurations")
        return pts

    def _integrate(self, q: np.ndarray, pps: int, tangents: bool) -> np.ndarray:
        if self._kernel is not None:
            return self._integrate_c(q, pps, tangents)
        return self._integrate_numpy(q, pps, tangents)

    # the kernel handle and its pointers cannot be pickled (a joblib worker receiving a
    # controller): a FastHybrid travels as its HybridModel and options and is rebuilt
    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (self.model, self.chunk, self._requested_backend, self.jacobian_precision))

    @classmethod
    def load(cls, path: str | os.PathLike[str], **kwargs: Any) -> FastHybrid:
        """:meth:`HybridModel.load` then wrap (``kwargs``: those of the constructor)."""
        return cls(HybridModel.load(path), **kwargs)

    @property
    def nq(self) -> int:
        return self.spec.nq

    def _pps(self, pps: int | None) -> int:
        return self.points_per_segment if pps is None else check_points_per_segment(pps)

    # ------------------------------------------------------------------ core
    def _integrate_numpy(self, q: np.ndarray, pps: int, tangents: bool) -> np.ndarray:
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


def _rebuild(model: HybridModel, chunk: int, backend: str, jacobian_precision: str) -> FastHybrid:
    return FastHybrid(model, chunk=chunk, backend=backend, jacobian_precision=jacobian_precision)


_FAST: dict[str, FastHybrid] = {}


def load_fast(path: str | os.PathLike[str]) -> FastHybrid:
    """:func:`~cwbc.learn.hybrid.load_cached` wrapped in a :class:`FastHybrid` (defaults), once
    per process and path: a drop-in ``model`` for controllers, faster than the torch model."""
    key = str(path)
    if key not in _FAST:
        _FAST[key] = FastHybrid(load_cached(key))
    return _FAST[key]
