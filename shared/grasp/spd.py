"""Support Pose Decomposition (SPD, thesis 3.2.2): one 6-DoF TCP pose -> 42 5-DoF NeRF queries.

Conventions
-----------
- Gripper frame = TCP frame of `shared.geometry.gripper.GripperConfig`: origin at the TCP, +z the
  approach direction (palm -> fingertips), +x the closing axis, +y along the finger width.
- A pose is a position (..., 3) and a quaternion (..., 4) in (x, y, z, w) order that map
  gripper-frame points into the world frame (as in `shared.grasp.poses`). The quaternion need not
  be unit: it is normalised inside, so the decomposition only depends on its direction.
- Six base frames in the gripper frame, in this fixed order:

    0  palm   (0, +palm_y, 0)                     identity rotation   (z = +z)
    1  palm   (0, -palm_y, 0)                     identity rotation   (z = +z)
    2  finger (+finger_x, +finger_y, finger_z)    -90 deg about y     (z = -x, inward)
    3  finger (+finger_x, -finger_y, finger_z)    -90 deg about y     (z = -x, inward)
    4  finger (-finger_x, +finger_y, finger_z)    +90 deg about y     (z = +x, inward)
    5  finger (-finger_x, -finger_y, finger_z)    +90 deg about y     (z = +x, inward)

- Along each base frame's own z axis, 2 * half_steps + 1 support poses at k * spacing for
  k = -half_steps .. half_steps (7 poses, k = -3..3, by default).
- Query i = base * (2 * half_steps + 1) + (k + half_steps): base-major, then k ascending.
- Each query is a point and a unit direction; the direction is the support pose's z axis (the
  palm queries look along the approach direction, the finger queries towards the grasp centre).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from shared.grasp.poses import quat_to_matrix

if TYPE_CHECKING:  # the gripper module imports pybullet; the SPD only needs two of its numbers
    from shared.geometry.gripper import GripperConfig

NUM_BASE_FRAMES = 6
FINGER_AXIS_BEHIND_TIPS = 0.0075  # the finger axes lie this far behind the fingertips (m)


@dataclass(frozen=True)
class SupportPoseGeometry:
    """Where the support poses sit in the gripper frame (metres). Defaults = the thesis's implementation."""

    palm_y: float = 0.015
    finger_x: float = 0.02
    finger_y: float = 0.015
    finger_z: float = 0.0125
    spacing: float = 0.005
    half_steps: int = 3  # offsets k = -half_steps .. half_steps along each base frame's z

    @property
    def poses_per_axis(self) -> int:
        return 2 * self.half_steps + 1

    @property
    def num_poses(self) -> int:
        return NUM_BASE_FRAMES * self.poses_per_axis

    @classmethod
    def for_gripper(
        cls, cfg: GripperConfig, spacing: float = 0.005, half_steps: int = 3, finger_x: float = 0.02
    ) -> SupportPoseGeometry:
        """The SPD tied to a gripper's geometry.

        - finger_z = tip_offset - 7.5 mm: the finger axes run 7.5 mm behind the fingertips, as in
          the thesis (20 mm tip offset -> 12.5 mm).
        - palm_y = finger_y = half the pad width rounded to the nearest multiple of `spacing`
          (27 mm pads -> 13.5 mm -> 15 mm, the thesis's value), so the two axis rows bracket
          the pads on the SPD's own grid; never less than one spacing.
        - finger_x is not a gripper dimension (the opening varies); it stays at the thesis's 20 mm,
          which puts the finger queries at |x| in [5, 35] mm.
        """
        half_width = max(1, round(cfg.pad_width / 2 / spacing)) * spacing
        return cls(
            palm_y=half_width,
            finger_x=finger_x,
            finger_y=half_width,
            finger_z=cfg.tip_offset - FINGER_AXIS_BEHIND_TIPS,
            spacing=spacing,
            half_steps=half_steps,
        )

    def base_frames(
        self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins (6, 3) and z axes (6, 3) of the base frames in the gripper frame (order above)."""
        px, fx, fy, fz = self.palm_y, self.finger_x, self.finger_y, self.finger_z
        origins = torch.tensor(
            [[0, px, 0], [0, -px, 0], [fx, fy, fz], [fx, -fy, fz], [-fx, fy, fz], [-fx, -fy, fz]],
            dtype=dtype,
            device=device,
        )
        # R_y(-90 deg) maps z to -x (the +x fingers), R_y(+90 deg) maps z to +x (the -x fingers)
        axes = torch.tensor(
            [[0, 0, 1], [0, 0, 1], [-1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=dtype, device=device
        )
        return origins, axes

    def support_frames(
        self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The fixed gripper-frame support poses: positions (42, 3) and z directions (42, 3), in query order."""
        origins, axes = self.base_frames(dtype, device)
        k = torch.arange(-self.half_steps, self.half_steps + 1, dtype=dtype, device=device) * self.spacing
        positions = origins[:, None, :] + k[None, :, None] * axes[:, None, :]  # (6, 7, 3)
        directions = axes[:, None, :].expand(-1, self.poses_per_axis, -1)
        return positions.reshape(-1, 3), directions.reshape(-1, 3)


def decompose(
    position: torch.Tensor, quaternion: torch.Tensor, geometry: SupportPoseGeometry = SupportPoseGeometry()
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame queries of TCP poses (..., 3) / (..., 4): points (..., 42, 3) and unit dirs (..., 42, 3).

    point_i = R(q) p_i + position, dir_i = R(q) z_i with (p_i, z_i) = `geometry.support_frames()`.
    Differentiable in position and quaternion (and vmap/forward-AD friendly).
    """
    offsets, axes = geometry.support_frames(position.dtype, position.device)
    R = quat_to_matrix(quaternion)  # (..., 3, 3)
    points = position[..., None, :] + torch.einsum("...ij,kj->...ki", R, offsets)
    dirs = torch.einsum("...ij,kj->...ki", R, axes)
    return points, dirs
