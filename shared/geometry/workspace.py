"""The grasp workspace: the box above the table in which objects rest and grasps are sought.

World frame: origin at the centre of the table top, z up; the box is
[-0.25, 0.25] x [-0.25, 0.25] x [0, 0.3] m by default (the table-centred box that scenes and
policies share).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box by its lower and upper corners (world frame, metres)."""

    lower: tuple[float, float, float] = (-0.25, -0.25, 0.0)
    upper: tuple[float, float, float] = (0.25, 0.25, 0.3)

    @property
    def half_x(self) -> float:
        return (self.upper[0] - self.lower[0]) / 2

    @property
    def half_y(self) -> float:
        return (self.upper[1] - self.lower[1]) / 2

    @property
    def height(self) -> float:
        return self.upper[2] - self.lower[2]

    def contains(self, point: Any, margin: float = 0.0) -> bool:
        p = np.asarray(point)
        return bool(np.all(p >= np.asarray(self.lower) - margin) and np.all(p <= np.asarray(self.upper) + margin))

    def tensors(self, like: Any) -> tuple[Any, Any]:
        """The corners as tensors of `like`'s dtype and device (torch, without importing it here)."""
        return like.new_tensor(self.lower), like.new_tensor(self.upper)
