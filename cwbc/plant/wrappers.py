"""Closed-loop realism around any plant: first-order actuator lag and sensor noise.

Both wrap an object with the plant protocol (``reset(q0)``, ``apply(q_cmd, dt) -> q``,
``backbone(pps=None) -> (m, 3)``) and have that protocol themselves, so they stack:
``SensorNoise(ActuatorLag(CosseratPlant(spec), tau=0.05), sigma_q=1e-5, rng=rng)``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from ..robot import RobotSpec
from .protocol import Plant

__all__ = ["ActuatorLag", "SensorNoise"]


class _RobotPlant(Plant, Protocol):
    """A plant that also says which robot it is and its default backbone sampling (what the
    wrappers pass on)."""

    @property
    def spec(self) -> RobotSpec: ...

    @property
    def points_per_segment(self) -> int: ...


class ActuatorLag:
    """First-order actuator dynamics ``tau dq/dt = q_cmd - q`` (exact discretization:
    ``q <- q + (1 - exp(-dt / tau)) (q_cmd - q)``).  ``tau`` in seconds (> 0).

    The commanded value must be inside the robot's limits (checked); since the response is a
    convex combination of the current state and the command, it stays inside them too.
    """

    def __init__(self, plant: _RobotPlant, tau: float) -> None:
        tau = float(tau)
        if not math.isfinite(tau) or tau <= 0:
            raise ValueError(f"tau (actuator time constant) must be > 0 s, got {tau}")
        self.plant = plant
        self.spec = plant.spec
        self.tau = tau
        self.q = self.spec.zero()

    @property
    def points_per_segment(self) -> int:
        return self.plant.points_per_segment

    def reset(self, q0: ArrayLike) -> None:
        self.q = self.spec.check(q0, "q0").astype(float).copy()
        self.plant.reset(self.q)

    def apply(self, q_cmd: ArrayLike, dt: float) -> np.ndarray:
        q_cmd = self.spec.check(q_cmd, "q_cmd")
        dt = float(dt)
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        alpha = 1.0 - math.exp(-dt / self.tau)
        self.q = self.q + alpha * (q_cmd - self.q)
        return self.plant.apply(self.q, dt)

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray:
        return self.plant.backbone(points_per_segment)


class SensorNoise:
    """Gaussian measurement noise on what the controller sees.

    ``apply`` returns the *measured* actuation ``q + N(0, sigma_q^2)``; ``measured_backbone``
    the backbone with ``N(0, sigma_backbone^2)`` per coordinate.  ``backbone`` stays the true
    shape, so metrics are computed on the robot, not on the noisy measurement.  Randomness
    only through the given ``numpy.random.Generator``.
    """

    def __init__(
        self, plant: _RobotPlant, rng: np.random.Generator, sigma_q: float = 0.0, sigma_backbone: float = 0.0
    ) -> None:
        for name, v in (("sigma_q", sigma_q), ("sigma_backbone", sigma_backbone)):
            if not math.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"{name} must be >= 0 m, got {v}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator (seeded from the run seed)")
        self.plant = plant
        self.spec = plant.spec
        self.rng = rng
        self.sigma_q = float(sigma_q)
        self.sigma_backbone = float(sigma_backbone)

    @property
    def points_per_segment(self) -> int:
        return self.plant.points_per_segment

    def reset(self, q0: ArrayLike) -> None:
        self.plant.reset(q0)

    def apply(self, q_cmd: ArrayLike, dt: float) -> np.ndarray:
        q = self.plant.apply(q_cmd, dt)
        return q + self.sigma_q * self.rng.standard_normal(q.shape)

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray:
        return self.plant.backbone(points_per_segment)

    def measured_backbone(self, points_per_segment: int | None = None) -> np.ndarray:
        pts = self.plant.backbone(points_per_segment)
        return pts + self.sigma_backbone * self.rng.standard_normal(pts.shape)
