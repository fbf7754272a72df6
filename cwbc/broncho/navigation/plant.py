"""The robot's body in the airway: the plant that the metrics, the camera and the wall see
(:class:`AirwayPlant`), the rigid wall it cannot be pushed through (:func:`_wall_blocks`), and the
controller's model corrected by the measured shape (:class:`ShapeCorrectedModel`, from
:mod:`cwbc.control.feedback`)."""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike

from ...control.feedback import ShapeCorrectedModel
from ...model import backbone as model_backbone
from ...plant import CosseratPlant
from ...robot import RobotSpec
from ..insertion import ContactMonitor, InsertionStage, transport_frame
from .config import PLANTS

__all__ = ["AirwayPlant", "ShapeCorrectedModel"]


class AirwayPlant:
    """The robot's body in the airway as the plant makes it: the truth that the metrics, the
    camera, the wall and the shape sensing see (the controller's model may differ from it).

    spec : RobotSpec; kind : "nominal" (the kinematic model) or "cosserat"
    (:class:`cwbc.plant.CosseratPlant`: material, tendon coupling and loads from ``spec.plant``);
    gravity : (3,) m/s^2 in the phantom's frame, turned into the base frame at every call (the
    base turns as it moves along the trail; the Cosserat plant only).

    The actuation follows the command exactly (:meth:`apply`).  :meth:`backbone` is the static
    equilibrium in the base frame, :meth:`body_world` the same in the phantom's frame with the
    frames: the Cosserat solver gives points only, so the tip frame is the model's turned
    (minimal rotation) onto the plant's tip tangent, taken from the last three points by a
    second-order one-sided difference (error ~ (kappa ds)^2 / 3, 3 mRad at 20 1/m and 5 mm).
    """

    def __init__(self, spec: RobotSpec, kind: str = "nominal", gravity: ArrayLike = (0.0, -9.81, 0.0)) -> None:
        if kind not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {kind!r}")
        self.spec = spec
        self.kind = kind
        self.gravity = np.asarray(gravity, dtype=float)
        if self.gravity.shape != (3,) or not np.all(np.isfinite(self.gravity)):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2), got {gravity!r}")
        self._rod = CosseratPlant(spec) if kind == "cosserat" else None
        self._memo: dict[tuple[bytes, bytes, int], np.ndarray] = {}

    @property
    def is_model(self) -> bool:
        """True when the plant is the controller's own kinematic model."""
        return self._rod is None

    def apply(self, q_cmd: ArrayLike) -> np.ndarray:
        """The actuation the robot takes for the command (exactly the command)."""
        return self.spec.check(q_cmd, "q_cmd").astype(float).copy()

    def backbone(self, q: ArrayLike, pps: int, R_base: np.ndarray) -> np.ndarray:
        """Backbone points ``(m, 3)`` in the base frame for one actuation ``q (nq,)``, with the base
        turned by ``R_base`` (world_from_base) against gravity."""
        q = np.asarray(q, dtype=float)
        if self._rod is None:
            return model_backbone(self.spec, q, pps)
        key = (q.tobytes(), np.asarray(R_base, dtype=float).tobytes(), int(pps))
        x = self._memo.get(key)
        if x is None:
            self._rod.set_load(gravity=np.asarray(R_base).T @ self.gravity)
            x = self._rod.equilibrium(q, pps)
            if len(self._memo) > 64:
                self._memo.clear()
            self._memo[key] = x
        return x.copy()

    @overload
    def body_world(self, stage: InsertionStage, q: ArrayLike, pps: int, frames: Literal[False] = ...) -> np.ndarray: ...

    @overload
    def body_world(
        self, stage: InsertionStage, q: ArrayLike, pps: int, frames: Literal[True]
    ) -> tuple[np.ndarray, np.ndarray]: ...

    @overload
    def body_world(
        self, stage: InsertionStage, q: ArrayLike, pps: int, frames: bool = ...
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...

    def body_world(
        self, stage: InsertionStage, q: ArrayLike, pps: int, frames: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The body at ``q`` with the stage's base pose, in the phantom's frame ``(m, 3)`` (and
        rotations ``(m, 3, 3)``, world_from_point, when ``frames``)."""
        if self._rod is None:
            return stage.backbone_world(q, pps, frames=frames)
        x = self.backbone(q, pps, stage.R)
        if not frames:
            return stage.to_world(x)
        _, Rm = model_backbone(self.spec, q, pps, frames=True)
        t = 3.0 * x[-1] - 4.0 * x[-2] + x[-3]
        Rm = Rm.copy()
        Rm[-1] = transport_frame(Rm[-1], t / np.linalg.norm(t))
        return stage.to_world(x), np.einsum("ij,mjk->mik", stage.R, Rm)


def _wall_blocks(
    stage: InsertionStage,
    monitor: ContactMonitor,
    spec: RobotSpec,
    q: np.ndarray,
    q_cmd: np.ndarray,
    advance: float,
    c_now: float,
    max_penetration: float,
    pps: int,
    plant: AirwayPlant | None = None,
) -> tuple[np.ndarray, float]:
    """The wall stops the robot: a step (actuation change and insertion) that would push the body
    (the plant's, :class:`AirwayPlant`; default the kinematic model) more than ``max_penetration``
    into the wall, and deeper than it is now, is not taken; the insertion alone, then the
    actuation change alone, are tried instead.  Advances the stage by what is taken; returns
    (actuation, insertion distance)."""
    floor = min(-max_penetration, c_now)

    def ok(qq: np.ndarray) -> bool:
        X = stage.backbone_world(qq, pps) if plant is None else plant.body_world(stage, qq, pps)
        return float(monitor.clearance(X).min()) >= floor

    saved = (stage.s_base, stage.p.copy(), stage.R.copy(), stage.inserted)
    moved = stage.advance(advance)
    if ok(q_cmd):
        return q_cmd, moved
    if ok(q):
        return q.copy(), moved
    stage.s_base, stage.p, stage.R, stage.inserted = saved
    if ok(q_cmd):
        return q_cmd, 0.0
    return q.copy(), 0.0
