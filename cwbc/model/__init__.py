"""The physics backbone: batch numpy kinematics, CasADi symbolic model, Jacobians."""

from .jacobian import central_jacobian, exact_jacobian, jacobian
from .kinematics import backbone, tip

__all__ = ["backbone", "tip", "jacobian", "central_jacobian", "exact_jacobian"]
