"""Rigid transforms and the pinhole camera model (numpy)."""

from shared.geometry.camera import (
    CameraIntrinsics,
    look_at,
    project_points,
    spherical_camera_pose,
)
from shared.geometry.transforms import (
    Pose,
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
)

__all__ = [
    "CameraIntrinsics",
    "Pose",
    "look_at",
    "matrix_to_quat",
    "project_points",
    "quat_multiply",
    "quat_to_matrix",
    "spherical_camera_pose",
]
