"""The robot's body in the airway: the plant that the metrics, the camera and the wall see
(:class:`AirwayPlant`), the rigid wall it cannot be pushed through (:func:`_wall_blocks`) or the
compliant body that the wall deflects (:class:`cwbc.plant.contact.ContactRod` against
:func:`compliant_wall_grid`, stepped by :func:`_compliant_step`), and the controller's model corrected by the measured shape
(:class:`ShapeCorrectedModel`, from :mod:`cwbc.control.feedback`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike

from ...control.feedback import ShapeCorrectedModel
from ...geometry import GridSDF
from ...model import backbone as model_backbone
from ...plant import CosseratPlant
from ...plant.contact import ContactRod, ContactSolution, ContactSolveError
from ...robot import RobotSpec
from ..airway import Airway
from ..insertion import ContactMonitor, InsertionStage, transport_frame
from .config import PLANTS, WALLS

__all__ = ["AirwayPlant", "ShapeCorrectedModel", "compliant_wall_grid"]


def compliant_wall_grid(airway: Airway, route: Sequence[str], spacing: float = 0.002, margin: float = 0.02) -> GridSDF:
    """The TRUE airway's signed distance (the whole tree, as :meth:`Airway.signed_distance`)
    sampled over the box of the route's branches plus ``margin`` (m) every ``spacing`` (m): the
    field the compliant body meets (its tricubic spline errs by ~1e-6 m on the walls at 2 mm;
    it smooths the distance's ridges, e.g. on a lumen's centreline, over ~ 2 spacing, far from
    a wall the body touches wherever the lumen is 2 spacing wider than the body, 4 mm, as in
    every branch of the default phantom).  Building it costs ~10 s per route (1.5-2 M nodes),
    and the contact rod's derivatives of its spline ~30 s more, once per trial.  Side branches inside the box are open lumen; outside the box the field is
    extrapolated from its faces (the body of a trial that leaves the route's neighbourhood is
    measured by the exact distance, :class:`ContactMonitor`, but pushed by that extrapolation)."""
    sub = [airway.branch(n) for n in route]
    lo = np.min([(b.points - b.radius[:, None]).min(0) for b in sub], axis=0) - margin
    hi = np.max([(b.points + b.radius[:, None]).max(0) for b in sub], axis=0) + margin
    return GridSDF.sample(airway.signed_distance, lo, hi, spacing)


class AirwayPlant:
    """The robot's body in the airway as the plant makes it: the truth that the metrics, the
    camera, the wall and the shape sensing see (the controller's model may differ from it).

    spec : RobotSpec; kind : "nominal" (the kinematic model) or "cosserat"
    (:class:`cwbc.plant.CosseratPlant`: material, tendon coupling and loads from ``spec.plant``);
    gravity : (3,) m/s^2 in the phantom's frame, turned into the base frame at every call (the
    base turns as it moves along the trail; the Cosserat plant only).
    wall : "rigid" (the default: the body is the plant's free shape and :func:`_wall_blocks`
    stops a step that pushes it into the wall) or "compliant": the body is
    :class:`cwbc.plant.contact.ContactRod` clamped at the stage's base pose and pushed back by
    the wall of ``wall_sdf`` (a :class:`GridSDF` of the true airway, :func:`compliant_wall_grid`),
    so a body pushed from its base deflects along the wall; with ``kind`` "nominal" the rod is
    weightless and uncoupled (in free space the kinematic model, to the RK4 error), with
    "cosserat" it carries ``spec.plant``'s coupling and ``gravity``.  :attr:`last_contact` is
    the last solve's :class:`~cwbc.plant.contact.ContactSolution` (penetration, wall force).

    The actuation follows the command exactly (:meth:`apply`).  :meth:`backbone` is the static
    equilibrium in the base frame, :meth:`body_world` the same in the phantom's frame with the
    frames: the Cosserat solver gives points only, so the tip frame is the model's turned
    (minimal rotation) onto the plant's tip tangent, taken from the last three points by a
    second-order one-sided difference (error ~ (kappa ds)^2 / 3, 3 mRad at 20 1/m and 5 mm).
    """

    def __init__(
        self,
        spec: RobotSpec,
        kind: str = "nominal",
        gravity: ArrayLike = (0.0, -9.81, 0.0),
        wall: str = "rigid",
        wall_sdf: GridSDF | None = None,
    ) -> None:
        if kind not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {kind!r}")
        if wall not in WALLS:
            raise ValueError(f"wall must be one of {', '.join(WALLS)}, got {wall!r}")
        if (wall == "compliant") != (wall_sdf is not None):
            raise ValueError(
                "wall_sdf (a GridSDF of the airway, compliant_wall_grid) is needed with, and only with, wall='compliant'"
            )
        self.wall = wall
        self.spec = spec
        self.kind = kind
        self.gravity = np.asarray(gravity, dtype=float)
        if self.gravity.shape != (3,) or not np.all(np.isfinite(self.gravity)):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2), got {gravity!r}")
        self._rod = CosseratPlant(spec) if kind == "cosserat" and wall == "rigid" else None
        self._contact: ContactRod | None = None
        if wall_sdf is not None:
            body = spec
            if kind == "nominal":  # the ideal body: weightless, no tendon coupling
                body = dataclasses.replace(
                    spec, plant=dataclasses.replace(spec.plant, gravity=(0.0, 0.0, 0.0), tendon_coupling=0.0)
                )
            self._contact = ContactRod(body, wall_sdf)
            self._contact.set_load(gravity=self.gravity if kind == "cosserat" else np.zeros(3))
        self.last_contact: ContactSolution | None = None
        self._memo: dict[tuple[bytes, ...], np.ndarray] = {}

    @property
    def is_model(self) -> bool:
        """True when the plant is the controller's own kinematic model."""
        return self._rod is None and self._contact is None

    def apply(self, q_cmd: ArrayLike) -> np.ndarray:
        """The actuation the robot takes for the command (exactly the command)."""
        return self.spec.check(q_cmd, "q_cmd").astype(float).copy()

    def backbone(self, q: ArrayLike, pps: int, R_base: np.ndarray, p_base: ArrayLike | None = None) -> np.ndarray:
        """Backbone points ``(m, 3)`` in the base frame for one actuation ``q (nq,)``, with the base
        turned by ``R_base`` (world_from_base) against gravity, and at ``p_base (3,)`` (the
        compliant wall needs it; the others ignore it)."""
        q = np.asarray(q, dtype=float)
        if self._contact is not None:
            if p_base is None:
                raise ValueError("p_base (the stage's base position) is needed with wall='compliant'")
            pb = np.asarray(p_base, dtype=float)
            Rb = np.asarray(R_base, dtype=float)
            key_c = (q.tobytes(), Rb.tobytes(), pb.tobytes(), str(int(pps)).encode())
            x = self._memo.get(key_c)
            if x is None:
                self.last_contact = self._contact.solve(q, pb, Rb, pps)
                x = self.last_contact.points
                if len(self._memo) > 64:
                    self._memo.clear()
                self._memo[key_c] = x
            return x.copy()
        if self._rod is None:
            return model_backbone(self.spec, q, pps)
        key = (q.tobytes(), np.asarray(R_base, dtype=float).tobytes(), str(int(pps)).encode())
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
        if self.is_model:
            return stage.backbone_world(q, pps, frames=frames)
        x = self.backbone(q, pps, stage.R, stage.p)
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


def _compliant_step(
    stage: InsertionStage, plant: AirwayPlant, q: np.ndarray, q_cmd: np.ndarray, advance: float, pps: int
) -> tuple[np.ndarray, float, bool]:
    """The compliant wall's step: the actuation change and the insertion, the body solved
    against the wall (:meth:`AirwayPlant.body_world`).  Where the rod has no equilibrium that its
    solver finds (:class:`~cwbc.plant.contact.ContactSolveError`: e.g. a shaft pushed from its
    base past a limit point against a pinned tip, where a real one snaps through), the insertion
    with the old actuation, then the actuation change without the insertion, then neither (the
    body stays the last solved one) are tried, as :func:`_wall_blocks` tries them for a step into
    the rigid wall.  Advances the stage by what is taken; returns (actuation, insertion distance,
    whether the commanded step was refused)."""
    saved = (stage.s_base, stage.p.copy(), stage.R.copy(), stage.inserted)

    def ok(qq: np.ndarray) -> bool:
        try:
            plant.body_world(stage, qq, pps)
        except ContactSolveError:
            return False
        return True

    moved = stage.advance(advance)
    if ok(q_cmd):
        return q_cmd, moved, False
    if ok(q):
        return q.copy(), moved, True
    stage.s_base, stage.p, stage.R, stage.inserted = saved
    if ok(q_cmd):
        return q_cmd, 0.0, True
    return q.copy(), 0.0, True
