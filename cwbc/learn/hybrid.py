"""The trained hybrid model behind the interface the controllers use.

:class:`HybridModel` wraps :class:`~cwbc.learn.anode.HybridBackbone` (evaluated in float64) with
numpy in and out, like :func:`cwbc.backbone` and :func:`cwbc.jacobian`:

* ``backbone(q (..., nq), points_per_segment) -> (..., m, 3)``
* ``jacobian(q (..., nq), points_per_segment) -> (..., 3m, nq)`` -- batch central differences,
  all ``2 nq`` perturbations of every ``q`` in one torch batch
* ``tip(q) -> (..., 3)``

``HybridModel.load(DIR)`` reads ``DIR/model.pt`` written by :func:`cwbc.learn.train.train_residual`.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike

from ..io import write_bytes_atomic
from ..model.jacobian import DEFAULT_EPS
from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec
from .anode import HybridBackbone, HybridConfig

__all__ = ["HybridModel", "MODEL_FORMAT", "load_cached"]

MODEL_FORMAT = "cwbc-hybrid-model/1"


class HybridModel:
    """Physics backbone + learned residual with numpy batch evaluation.

    Parameters
    ----------
    spec : RobotSpec
        The robot the model describes (its geometry defines the nominal ODE).
    config : HybridConfig
    state_dict : dict, optional
        Trained parameters of :class:`HybridBackbone`; None = untrained (the residual is zero).
    points_per_segment : int
        Default sampling (the one it was trained with).
    chunk : int
        Largest torch batch per call (memory bound).
    """

    def __init__(
        self,
        spec: RobotSpec,
        config: HybridConfig | None = None,
        state_dict: Mapping[str, torch.Tensor] | None = None,
        points_per_segment: int = 10,
        chunk: int = 8192,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.spec = spec
        self.config = config or HybridConfig()
        self.module = HybridBackbone(spec, self.config, residual=True)
        if state_dict is not None:
            # robot constants are recomputed from ``spec`` in float64 (older files stored them)
            consts = {name for name, _ in self.module.named_buffers()} - set(self.module.state_dict())
            self.module.load_state_dict({k: v for k, v in state_dict.items() if k not in consts})
        self.module = self.module.double().eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.points_per_segment = check_points_per_segment(points_per_segment)
        self.chunk = int(chunk)
        self.info = dict(info or {})

    @property
    def nq(self) -> int:
        return self.spec.nq

    # ------------------------------------------------------------------- evaluation
    def _pps(self, pps: int | None) -> int:
        return self.points_per_segment if pps is None else check_points_per_segment(pps)

    def _eval_flat(self, flat: np.ndarray, pps: int) -> np.ndarray:
        out = np.empty((flat.shape[0], self.spec.n_segments * pps, 3))
        with torch.no_grad():
            for a in range(0, flat.shape[0], self.chunk):
                b = min(a + self.chunk, flat.shape[0])
                out[a:b] = self.module(torch.from_numpy(np.ascontiguousarray(flat[a:b])), pps).numpy()
        return out

    def backbone(self, q: ArrayLike, points_per_segment: int | None = None) -> np.ndarray:
        """Backbone points ``(..., m, 3)`` (metres) for actuation ``q (..., nq)``.  Limits are not
        enforced (as :func:`cwbc.backbone`)."""
        pps = self._pps(points_per_segment)
        q = self.spec.validate_q(q)
        flat = q.reshape(-1, self.nq)
        return self._eval_flat(flat, pps).reshape(q.shape[:-1] + (self.spec.n_segments * pps, 3))

    def tip(self, q: ArrayLike) -> np.ndarray:
        """Tip position ``(..., 3)``."""
        return self.backbone(q, 1)[..., -1, :]

    def jacobian(self, q: ArrayLike, points_per_segment: int | None = None, eps: float = DEFAULT_EPS) -> np.ndarray:
        """Central-difference Jacobian ``(..., 3m, nq)``, rows point by point (x, y, z of point 1,
        ...); the ``2 nq`` perturbed configurations of all ``q`` go through torch as one batch."""
        eps = float(eps)
        if not np.isfinite(eps) or eps <= 0:
            raise ValueError(f"eps (finite-difference step) must be a positive number of metres, got {eps}")
        pps = self._pps(points_per_segment)
        q = self.spec.validate_q(q)
        nq = self.nq
        delta = np.concatenate([np.eye(nq), -np.eye(nq)]) * eps
        pts = self.backbone(q[..., None, :] + delta, pps)  # (..., 2nq, m, 3)
        flat = pts.reshape(q.shape[:-1] + (2 * nq, -1))
        J: np.ndarray = np.swapaxes(flat[..., :nq, :] - flat[..., nq:, :], -1, -2) * (0.5 / eps)
        return J

    def autograd_jacobian(self, q: ArrayLike, points_per_segment: int | None = None) -> np.ndarray:
        """Exact Jacobian ``(3m, nq)`` of one ``q (nq,)`` by torch autograd (for checks)."""
        pps = self._pps(points_per_segment)
        q = self.spec.validate_q(q)
        if q.ndim != 1:
            raise ValueError(f"autograd_jacobian takes one q of shape ({self.nq},), got {q.shape}")
        n_out = 3 * self.spec.n_segments * pps
        # one batch of n_out copies of q: row r of J is the gradient of output r of copy r
        x = torch.from_numpy(np.repeat(q[None], n_out, axis=0)).requires_grad_(True)
        with torch.enable_grad():
            out = self.module(x, pps).reshape(n_out, n_out)
            torch.diagonal(out).sum().backward()  # type: ignore[no-untyped-call]  # torch leaves it unannotated
        return x.grad.numpy()  # type: ignore[union-attr]  # set by the backward pass above

    # ------------------------------------------------------------------- files
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save(
            {
                "format": MODEL_FORMAT,
                "config": self.config.to_dict(),
                "robot_toml": self.spec.to_toml_string(),
                "points_per_segment": self.points_per_segment,
                "state_dict": {k: v.detach().cpu() for k, v in self.module.state_dict().items()},
                "info": self.info,
            },
            buf,
        )
        return buf.getvalue()

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model file atomically."""
        write_bytes_atomic(path, self.to_bytes())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> HybridModel:
        """Load ``path`` (a ``model.pt`` file or a folder containing one)."""
        path = Path(path)
        if path.is_dir():
            path = path / "model.pt"
        if not path.exists():
            raise ValueError(f"model file {path} does not exist (train one with `cwbc train-residual`)")
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file
            raise ValueError(f"{path}: not a readable model file ({type(exc).__name__}: {exc})") from None
        if not isinstance(obj, dict) or obj.get("format") != MODEL_FORMAT:
            raise ValueError(f"{path}: not a cwbc hybrid model (expected format {MODEL_FORMAT!r})")
        spec = RobotSpec.from_toml_string(obj["robot_toml"], source=f"{path}: robot_toml")
        config = HybridConfig.from_dict(obj["config"])
        return cls(spec, config, obj["state_dict"], int(obj["points_per_segment"]), info=obj.get("info", {}))


_CACHE: dict[str, HybridModel] = {}


def load_cached(path: str | os.PathLike[str]) -> HybridModel:
    """:meth:`HybridModel.load`, once per process and path: every trial a worker runs shares the
    model (it is only read)."""
    key = str(path)
    if key not in _CACHE:
        _CACHE[key] = HybridModel.load(key)
    return _CACHE[key]
