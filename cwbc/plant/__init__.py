"""The simulated "real robot": a Cosserat rod plant, actuator lag and sensor noise."""

from .cosserat import CosseratPlant, build_solver
from .wrappers import ActuatorLag, SensorNoise

__all__ = ["CosseratPlant", "ActuatorLag", "SensorNoise", "build_solver"]
