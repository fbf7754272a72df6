"""The robot in simulation: the nominal kinematic plant, a Cosserat rod "real robot", the
Cosserat rod against a wall (:mod:`.contact`), actuator lag and sensor noise, the :class:`Plant` protocol they all satisfy, and plant factories
by name (:class:`PlantFactory`, :data:`PLANT_KINDS`)."""

from .contact import ContactRod, ContactSolution, ContactSolveError
from .cosserat import CosseratPlant, build_solver
from .factory import PLANT_KINDS, PlantFactory
from .nominal import NominalPlant
from .protocol import Plant
from .wrappers import ActuatorLag, SensorNoise

__all__ = [
    "Plant",
    "NominalPlant",
    "CosseratPlant",
    "ContactRod",
    "ContactSolution",
    "ContactSolveError",
    "ActuatorLag",
    "SensorNoise",
    "PlantFactory",
    "PLANT_KINDS",
    "build_solver",
]
