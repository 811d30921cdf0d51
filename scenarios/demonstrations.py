"""Scripted grasp demonstrations: a final TCP pose per object and a TCP trajectory leading to it.

Grasps are proposed from the object's geometry (a cuboid part of a prism, or the horizontal
principal axes of a YCB collision mesh) and kept only if `execute_grasp` lifts that object.
The trajectory starts at a random pose in the upper half of the workspace, passes a perturbed
pre-grasp and ends at the grasp; it is time-parametrised with speed limits and sampled every
30 physics steps (8 Hz at 240 Hz), the final pose held for 4 more samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from scenarios.grasping import GraspSettings, execute_grasp, gripper_of
from scenarios.world import SceneObject, World
from scenarios.ycb import YcbLibrary
from shared.dataset.scene import Demonstration
from shared.geometry import Pose
from shared.geometry.transforms import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_angle,
    quat_multiply,
    quat_slerp,
)

FINGER_CLEARANCE = 0.006  # fingertips stay this far above the table (m)
MAX_GRASP_DEPTH = 0.04  # fingertips go at most this far below the object's top


@dataclass(frozen=True)
class TrajectorySettings:
    sample_steps: int = 30  # physics steps between recorded samples (1/8 s at 240 Hz)
    hold_samples: int = 4
    linear_speed: float = 0.15  # m/s
    angular_speed: float = np.radians(60.0)  # rad/s
    start_tilt: float = np.radians(45.0)  # start orientation: grasp orientation tilted by up to this
    pregrasp_distance: float = 0.08
    pregrasp_position_noise: float = 0.015  # std (m) per axis
    pregrasp_rotation_noise: float = np.radians(10.0)  # std of the tilt angle


def _tcp_pose(
    centre: np.ndarray, approach: np.ndarray, closing: np.ndarray, tip_depth_point: np.ndarray, tip_offset: float
) -> Pose:
    """TCP pose whose fingertips reach `tip_depth_point` along `approach`, closing along `closing`."""
    z = approach / np.linalg.norm(approach)
    x = closing - np.dot(closing, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    tip = centre + np.dot(tip_depth_point - centre, z) * z
    return Pose(tip - tip_offset * z, matrix_to_quat(np.stack([x, y, z], axis=1)))


def prism_candidates(
    world: World, obj: SceneObject, parts: list[dict], settings: GraspSettings, tip_offset: float
) -> list[Pose]:
    """Grasps across a cuboid part: approach along its axis closest to world down, close across its narrower side."""
    pose = world.pose(obj.body)
    R = pose.rotation
    out = []
    for part in sorted(parts, key=lambda q: -np.prod(q["half_extents"])):
        half, centre = np.array(part["half_extents"]), pose.transform_points(np.array([part["centre"]]))[0]
        k = int(np.argmax(np.abs(R[2])))  # part axis most vertical
        approach = -R[:, k] * np.sign(R[2, k])
        others = [i for i in range(3) if i != k]
        for j in sorted(others, key=lambda i: half[i]):
            if 2 * half[j] > settings.opening - 0.02:
                continue
            top = centre - approach * half[k]
            depth = min(MAX_GRASP_DEPTH, 2 * half[k] - 0.004)
            tip = top + approach * depth
            tip[2] = max(tip[2], FINGER_CLEARANCE) if approach[2] < -0.7 else tip[2]
            long_axis = R[:, others[0] if j == others[1] else others[1]]
            long_half = half[others[0] if j == others[1] else others[1]]
            for shift in (0.0, 0.4, -0.4):
                c = centre + long_axis * shift * max(0.0, long_half - 0.015)
                out.append(_tcp_pose(c, approach, R[:, j], tip + (c - centre), tip_offset))
    return out


def ycb_candidates(
    world: World, obj: SceneObject, vertices: np.ndarray, settings: GraspSettings, tip_offset: float
) -> list[Pose]:
    """Top-down grasps across the mesh's horizontal principal axes, at a few points along the major one."""
    pts = world.pose(obj.body).transform_points(vertices)
    centre_xy = pts[:, :2].mean(0)
    evals, evecs = np.linalg.eigh(np.cov((pts[:, :2] - centre_xy).T))
    minor, major = evecs[:, 0], evecs[:, 1]
    approach = np.array([0.0, 0.0, -1.0])
    out = []
    for close_axis, along in ((minor, major), (major, minor)):
        along_coord = (pts[:, :2] - centre_xy) @ along
        for frac in (0.0, 0.25, -0.25, 0.5, -0.5):
            t = frac * along_coord.max() if frac > 0 else -frac * along_coord.min()
            band = pts[np.abs(along_coord - t) < 0.02]
            if len(band) < 3:
                continue
            across = (band[:, :2] - centre_xy) @ close_axis
            if across.max() - across.min() > settings.opening - 0.015:
                continue
            c_xy = centre_xy + along * t + close_axis * (across.max() + across.min()) / 2
            top = band[:, 2].max()
            tip_z = max(FINGER_CLEARANCE, top - min(MAX_GRASP_DEPTH, 0.7 * (top - band[:, 2].min())))
            c = np.array([c_xy[0], c_xy[1], top])
            out.append(
                _tcp_pose(
                    c,
                    approach,
                    np.array([close_axis[0], close_axis[1], 0.0]),
                    np.array([c_xy[0], c_xy[1], tip_z]),
                    tip_offset,
                )
            )
    return out


def _tilted(q: np.ndarray, rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return quat_multiply(axis_angle_to_quat(axis, angle), q)


def trajectory(
    grasp: Pose, rng: np.random.Generator, world: World, settings: TrajectorySettings = TrajectorySettings()
) -> np.ndarray:
    """TCP poses (T, 7): random start in the upper workspace half -> perturbed pre-grasp -> grasp."""
    ws = world.workspace
    start = Pose(
        rng.uniform([-ws.half_x, -ws.half_y, ws.height / 2], [ws.half_x, ws.half_y, ws.height]),
        _tilted(grasp.quaternion, rng, rng.uniform(0.0, settings.start_tilt)),
    )
    pre = grasp * Pose(np.array([0.0, 0.0, -settings.pregrasp_distance]), np.array([0.0, 0.0, 0.0, 1.0]))
    pre = Pose(
        pre.position + rng.normal(scale=settings.pregrasp_position_noise, size=3),
        _tilted(pre.quaternion, rng, abs(rng.normal(scale=settings.pregrasp_rotation_noise))),
    )
    dt = settings.sample_steps * world.time_step
    samples = [start.as_array()]
    for a, b in ((start, pre), (pre, grasp)):
        duration = cast(
            float,
            max(
                np.linalg.norm(b.position - a.position) / settings.linear_speed,
                quat_angle(a.quaternion, b.quaternion) / settings.angular_speed,
            ),
        )
        n = max(1, int(np.ceil(duration / dt)))
        for k in range(1, n + 1):
            s = k / n
            samples.append(
                np.concatenate([a.position + s * (b.position - a.position), quat_slerp(a.quaternion, b.quaternion, s)])
            )
    samples += [grasp.as_array()] * settings.hold_samples
    return np.stack(samples)


def demonstrate(
    world: World,
    obj: SceneObject,
    record: dict,
    ycb: YcbLibrary | None,
    rng: np.random.Generator,
    settings: GraspSettings = GraspSettings(),
) -> tuple[Demonstration | None, int]:
    """Try scripted grasps of `obj` until one lifts it; the world is restored after every try.

    Returns the demonstration (None if no candidate lifted it) and the number of tries.
    """
    gripper = gripper_of(world)  # loaded before saving, so the restored state has the same bodies
    if record["kind"] == "prism":
        candidates = prism_candidates(world, obj, record["prism"]["parts"], settings, gripper.cfg.tip_offset)
    else:
        assert ycb is not None  # ycb objects are only built with a library
        candidates = ycb_candidates(world, obj, ycb.vertices(obj.name), settings, gripper.cfg.tip_offset)
    state = world.p.saveState()
    try:
        for tries, grasp in enumerate(candidates[:8], start=1):
            outcome = execute_grasp(world, grasp, settings)
            world.p.restoreState(state)
            if outcome.success and outcome.object_index == obj.index:
                return Demonstration(obj.index, grasp, trajectory(grasp, rng, world)), tries
        return None, min(len(candidates), 8)
    finally:
        world.p.removeState(state)
