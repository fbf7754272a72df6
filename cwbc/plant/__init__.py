"""The robot in simulation: the nominal kinematic plant, a Cosserat rod "real robot",
actuator lag and sensor noise, the :class:`Plant` protocol they all satisfy, and plant factories
by name (:class:`PlantFactory`, :data:`PLANT_KINDS`)."""

from .cosserat import CosseratPlant, build_solver
from .factory import PLANT_KINDS, PlantFactory
from .nominal import NominalPlant
from .protocol import Plant
from .wrappers import ActuatorLag, SensorNoise

__all__ = [
    "Plant",
    "NominalPlant",
    "CosseratPlant",
    "ActuatorLag",
    "SensorNoise",
    "PlantFactory",
    "PLANT_KINDS",
    "build_solver",
]
