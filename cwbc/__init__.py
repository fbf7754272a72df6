"""cwbc -- continuum whole-body control.

Model, learn, simulate and control a tendon-driven continuum robot by its whole shape.

>>> import cwbc
>>> spec = cwbc.RobotSpec.default()
>>> cwbc.tip(spec, spec.zero())
array([0.  , 0.  , 0.15])
"""

from .model import backbone, jacobian, tip
from .robot import RobotSpec, SegmentSpec

__version__ = "0.1.0"

__all__ = ["RobotSpec", "SegmentSpec", "backbone", "tip", "jacobian", "__version__"]
