"""Pinhole cameras in the OpenCV convention (+x right, +y down, +z forward).

Pixel coordinates follow OpenCV too: the centre of pixel (row i, column j) is (u, v) = (j, i).
The same functions build the OpenGL matrices PyBullet renders with, so a rendered image and
`project_points` agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry.transforms import Pose

# Intel RealSense D415 colour stream at 640x480 (fx ~ fy ~ 615 px).
D415_WIDTH, D415_HEIGHT, D415_FOCAL = 640, 480, 615.0


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def d415(width: int = D415_WIDTH, height: int = D415_HEIGHT) -> CameraIntrinsics:
        """D415 colour intrinsics scaled to width x height (principal point at the centre)."""
        sx, sy = width / D415_WIDTH, height / D415_HEIGHT
        return CameraIntrinsics(width, height, D415_FOCAL * sx, D415_FOCAL * sy, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def opengl_projection(self, near: float, far: float) -> np.ndarray:
        """4x4 OpenGL projection whose viewport pixels match K (row 0 at the image top)."""
        w, h = self.width, self.height
        cx, cy = self.cx + 0.5, self.cy + 0.5  # OpenGL measures from the pixel edge
        return np.array(
            [
                [2 * self.fx / w, 0.0, 1 - 2 * cx / w, 0.0],
                [0.0, 2 * self.fy / h, 2 * cy / h - 1, 0.0],
                [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )


_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_view(world_from_camera: Pose) -> np.ndarray:
    """4x4 OpenGL view matrix (world -> GL eye frame) for an OpenCV camera pose."""
    return np.linalg.inv(world_from_camera.matrix() @ _CV_TO_GL)


def column_major(m: np.ndarray) -> list[float]:
    """A 4x4 matrix as the 16 column-major floats PyBullet expects."""
    return [float(x) for x in np.asarray(m).flatten(order="F")]


def linearize_depth(zbuffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z-depth (m, along the optical axis) from an OpenGL depth buffer in [0, 1]."""
    zbuffer = np.asarray(zbuffer, dtype=np.float64)  # float64: the buffer's precision matters near 1
    return (far * near / (far - (far - near) * zbuffer)).astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Pose:
    """Pose of an OpenCV camera at `eye` looking at `target`, image up towards `up`."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return Pose.from_matrix(m)


def spherical_camera_pose(
    radius: float, polar_deg: float, azimuth_deg: float, target: np.ndarray = np.zeros(3)
) -> Pose:
    """Camera on a sphere around `target`; polar from +z, azimuth from +x about +z."""
    p, a = np.radians(polar_deg), np.radians(azimuth_deg)
    offset = radius * np.array([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)])
    return look_at(np.asarray(target, dtype=np.float64) + offset, target)


def project_points(points_world: np.ndarray, world_from_camera: Pose, intrinsics: CameraIntrinsics):
    """Project world points: returns pixel coordinates (N, 2) as (u, v) and depths z (N,)."""
    cam = world_from_camera.inverse().transform_points(np.atleast_2d(points_world))
    z = cam[:, 2]
    uv = (cam[:, :2] / z[:, None]) * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    return uv, z
