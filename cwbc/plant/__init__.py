"""The robot in simulation: the nominal kinematic plant, a Cosserat rod "real robot",
actuator lag and sensor noise, and plant factories by name."""

from .cosserat import CosseratPlant, build_solver
from .factory import PLANT_KINDS, PlantFactory
from .nominal import NominalPlant
from .wrappers import ActuatorLag, SensorNoise

__all__ = ["NominalPlant", "CosseratPlant", "ActuatorLag", "SensorNoise", "PlantFactory", "PLANT_KINDS", "build_solver"]
