"""In-memory form of one rendered scene: what the renderer produces and the reader returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.geometry import CameraIntrinsics, Pose


@dataclass
class CameraView:
    """One calibrated camera measurement of a scene."""

    intrinsics: CameraIntrinsics
    world_from_camera: Pose  # OpenCV camera frame
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 where no surface
    ids: np.ndarray  # (H, W) uint8: 0 background, 255 table, k + 1 object k of the scene record


@dataclass
class Demonstration:
    """A demonstrated grasp of one object: its final TCP pose and the TCP trajectory to it."""

    object_index: int  # index into the scene record's "objects"
    grasp: Pose
    trajectory: np.ndarray  # (T, 7): x, y, z, qx, qy, qz, qw per sample (8 Hz); last = grasp


@dataclass
class SceneData:
    index: int
    record: dict[str, Any]  # the JSON scene record (scenario, seed, objects, light, views, ...)
    views: list[CameraView] = field(default_factory=list)
    demos: list[Demonstration] = field(default_factory=list)
