"""Rendering a world from a calibrated camera: RGB, metric depth and per-pixel object ids."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from scenarios.bullet import pybullet
from scenarios.world import TABLE_ID, World
from shared.geometry import CameraIntrinsics, Pose
from shared.geometry.camera import column_major, linearize_depth, opengl_view

RENDER_NEAR, RENDER_FAR = 0.05, 3.0  # clip planes of the rasteriser (not the NeRF bounds)
RENDERERS = ("tiny", "egl")
# Where each rasteriser samples a pixel, relative to the OpenGL pixel centre the projection
# assumes (measured against ray-plane intersections: tests/test_rendering.py). Rendering with the
# principal point shifted by minus this offset makes the images match the intrinsics exactly.
SAMPLE_OFFSET = {"tiny": (0.5, -0.5), "egl": (0.0, 0.0)}


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float]  # unit vector towards the light
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05

    def to_record(self) -> dict:
        return {
            "direction": list(self.direction),
            "ambient": self.ambient,
            "diffuse": self.diffuse,
            "specular": self.specular,
        }


def sample_light(rng: np.random.Generator) -> Light:
    """A random light direction in the upper hemisphere (elevation 30-85 deg)."""
    elevation = np.radians(rng.uniform(30.0, 85.0))
    azimuth = rng.uniform(-np.pi, np.pi)
    d = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation))
    return Light(direction=(float(d[0]), float(d[1]), float(d[2])))


class Renderer:
    """Renders `world` with the rasteriser it was created for (`World.renderer`)."""

    def __init__(self, world: World):
        self.world = world
        self.kind = world.renderer
        self._flag = pybullet.ER_BULLET_HARDWARE_OPENGL if self.kind == "egl" else pybullet.ER_TINY_RENDERER

    def _render_intrinsics(self, intrinsics: CameraIntrinsics) -> CameraIntrinsics:
        du, dv = SAMPLE_OFFSET[self.kind]
        return replace(intrinsics, cx=intrinsics.cx - du, cy=intrinsics.cy - dv)

    def raw(self, intrinsics: CameraIntrinsics, world_from_camera: Pose, light: Light):
        """PyBullet's getCameraImage for this camera: (width, height, rgba, zbuffer, segmentation)."""
        return self.world.p.getCameraImage(
            intrinsics.width,
            intrinsics.height,
            viewMatrix=column_major(opengl_view(world_from_camera)),
            projectionMatrix=column_major(
                self._render_intrinsics(intrinsics).opengl_projection(RENDER_NEAR, RENDER_FAR)
            ),
            lightDirection=list(light.direction),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=1,
            renderer=self._flag,
        )

    def render(self, intrinsics: CameraIntrinsics, world_from_camera: Pose, light: Light):
        """RGB (H, W, 3) uint8, depth (H, W) float32 metres (0: no surface), ids (H, W) uint8."""
        w, h, rgba, zbuf, seg = self.raw(intrinsics, world_from_camera, light)
        rgb = cv2.cvtColor(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4), cv2.COLOR_RGBA2RGB)
        seg = np.asarray(seg, dtype=np.int32).reshape(h, w)
        depth = linearize_depth(np.asarray(zbuf, dtype=np.float32).reshape(h, w), RENDER_NEAR, RENDER_FAR)
        depth[seg < 0] = 0.0
        # body id -> pixel id (0 background, TABLE_ID table, k + 1 object k); seg -1 is background
        lut = np.zeros(
            max([int(seg.max()), self.world.table, *(o.body for o in self.world.objects)]) + 2, dtype=np.uint8
        )
        lut[self.world.table + 1] = TABLE_ID
        for o in self.world.objects:
            lut[o.body + 1] = o.index + 1
        ids = lut[seg + 1]  # other bodies (the gripper) -> 0
        return rgb, depth, ids
