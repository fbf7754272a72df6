"""The nominal kinematic model as a plant (the default "robot" of a simulation)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..model import backbone as model_backbone
from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec

__all__ = ["NominalPlant"]


class NominalPlant:
    """The kinematic model as a plant: the actuation follows the command exactly.

    spec : RobotSpec; points_per_segment : default backbone sampling.  Plant protocol:
    ``reset(q0)``, ``apply(q_cmd (nq,), dt) -> q (nq,)``, ``backbone(pps=None) -> (m, 3)``.
    """

    def __init__(self, spec: RobotSpec, points_per_segment: int = 10) -> None:
        self.spec = spec
        self.points_per_segment = check_points_per_segment(points_per_segment)
        self.q = spec.zero()

    def reset(self, q0: ArrayLike) -> None:
        self.q = self.spec.check(q0, "q0").astype(float).copy()

    def apply(self, q_cmd: ArrayLike, dt: float) -> np.ndarray:
        self.q = self.spec.check(q_cmd, "q_cmd").astype(float).copy()
        return self.q.copy()

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray:
        pps = self.points_per_segment if points_per_segment is None else points_per_segment
        return model_backbone(self.spec, self.q, pps)
