"""The Plant protocol: what a simulated (or emulated) robot offers a closed loop."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Plant"]


@runtime_checkable
class Plant(Protocol):
    """The robot a closed loop drives.

    ``reset(q0 (nq,))``; ``apply(q_cmd (nq,), dt) -> q_actual (nq,)`` advances it by ``dt``
    seconds under the command; ``backbone(points_per_segment=None) -> (m, 3)`` its current
    backbone (``m = n_segments * points_per_segment``, the plant's own default when None).
    """

    def reset(self, q0: ArrayLike) -> None: ...

    def apply(self, q_cmd: ArrayLike, dt: float) -> np.ndarray: ...

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray: ...
