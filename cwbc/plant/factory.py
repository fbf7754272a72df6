"""Plants by name, as picklable factories for parallel trials (``cwbc simulate --plant``)."""

from __future__ import annotations

from dataclasses import dataclass

from .._checks import bounded, validate_fields
from ..robot import RobotSpec
from .cosserat import CosseratPlant
from .nominal import NominalPlant
from .protocol import Plant
from .wrappers import ActuatorLag

__all__ = ["PlantFactory", "PLANT_KINDS"]

PLANT_KINDS = ("nominal", "cosserat")


@dataclass(frozen=True)
class PlantFactory:
    """``PlantFactory(kind, lag_tau=None, points_per_segment=10)(spec) -> plant``.

    kind : "nominal" (the kinematic model) or "cosserat" (:class:`CosseratPlant`, whose
        material, gravity, load and coupling come from ``spec.plant``).
    lag_tau : first-order actuator time constant in seconds (None: no lag).
    """

    kind: str = "nominal"
    lag_tau: float | None = bounded(None, gt=0, optional=True, unit="s")
    points_per_segment: int = 10

    def __post_init__(self) -> None:
        if self.kind not in PLANT_KINDS:  # named as the option that sets it, --plant
            raise ValueError(f"plant must be one of {', '.join(PLANT_KINDS)}, got {self.kind!r}")
        validate_fields(self)

    @property
    def __name__(self) -> str:  # shown in summary.json
        return self.kind if self.lag_tau is None else f"{self.kind}+lag({self.lag_tau:g} s)"

    def __call__(self, spec: RobotSpec) -> Plant:
        plant = (CosseratPlant if self.kind == "cosserat" else NominalPlant)(spec, self.points_per_segment)
        return plant if self.lag_tau is None else ActuatorLag(plant, self.lag_tau)
