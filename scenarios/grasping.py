"""Executing a grasp with the floating gripper: the one function demonstrations and the evaluator use."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.gripper import Gripper
from scenarios.world import World
from shared.geometry import Pose
from shared.geometry.gripper import GripperConfig


@dataclass(frozen=True)
class GraspSettings:
    pregrasp_distance: float = 0.08  # start this far back along the approach axis (m)
    opening: float = 0.10  # pre-shaped opening (m) of the 0.14 m stroke: a finger fits inside a block ring
    approach_speed: float = 0.2  # m/s
    close_time: float = 0.5  # s, at most
    lift_height: float = 0.10  # m, straight up in the world
    lift_speed: float = 0.2  # m/s
    hold_time: float = 0.1  # s after lifting, before the check
    lifted_fraction: float = 0.5  # the object must rise by this fraction of lift_height


@dataclass(frozen=True)
class GraspOutcome:
    success: bool
    object_index: int | None  # the lifted object's index in the scene record, if any
    stage: str  # "pregrasp-collision", "approach-contact", "nothing-grasped", "dropped", "lifted"


def gripper_of(world: World, cfg: GripperConfig = GripperConfig()) -> Gripper:
    """The world's gripper, loaded (parked out of view) on first use."""
    if world.gripper is None or world.gripper.cfg != cfg:
        world.gripper = Gripper(world.p, cfg)
    return world.gripper


def _move(world: World, gripper: Gripper, start: Pose, goal: Pose, speed: float, stop_on_contact: bool) -> bool:
    """Drive the TCP along the straight line start -> goal; False if contact stopped it."""
    steps = max(1, int(np.ceil(np.linalg.norm(goal.position - start.position) / speed / world.time_step)))
    for k in range(1, steps + 1):
        gripper.command(Pose(start.position + (goal.position - start.position) * k / steps, goal.quaternion))
        world.step()
        if stop_on_contact and gripper.contacts():
            return False
    return True


def execute_grasp(
    world: World, pose: Pose, settings: GraspSettings = GraspSettings(), gripper_config: GripperConfig = GripperConfig()
) -> GraspOutcome:
    """Pre-grasp along the approach axis, approach (abort on contact), close, lift.

    `pose` is the TCP pose of the grasp. Afterwards the gripper opens and parks out of view;
    a lifted object is left where it falls (the caller removes it if it should go).
    """
    gripper = gripper_of(world, gripper_config)
    pre = pose * Pose(np.array([0.0, 0.0, -settings.pregrasp_distance]), np.array([0.0, 0.0, 0.0, 1.0]))
    try:
        gripper.set_opening(settings.opening)
        gripper.teleport(pre)
        bodies = [world.table] + [o.body for o in world.objects]
        if any(world.p.getClosestPoints(gripper.body, b, 0.0) for b in bodies):
            return GraspOutcome(False, None, "pregrasp-collision")
        if not _move(world, gripper, pre, pose, settings.approach_speed, stop_on_contact=True):
            return GraspOutcome(False, None, "approach-contact")

        heights = {o.index: world.pose(o.body).position[2] for o in world.objects}
        gripper.drive_fingers(0.0)
        for _ in range(int(settings.close_time / world.time_step) // 4):
            world.step(4)
            if gripper.finger_velocity() < 1e-3:
                break
        held = [o for o in world.objects if {0, 1} <= gripper.touching(o.body)]
        if not held:
            return GraspOutcome(False, None, "nothing-grasped")

        lifted = Pose(pose.position + [0.0, 0.0, settings.lift_height], pose.quaternion)
        _move(world, gripper, pose, lifted, settings.lift_speed, stop_on_contact=False)
        world.step(int(settings.hold_time / world.time_step))
        rises = {o.index: world.pose(o.body).position[2] - heights[o.index] for o in held}
        best = max(rises, key=rises.__getitem__)
        obj = world.object(best)
        if rises[best] >= settings.lifted_fraction * settings.lift_height and gripper.touching(obj.body):
            return GraspOutcome(True, best, "lifted")
        return GraspOutcome(False, None, "dropped")
    finally:
        gripper.park()
