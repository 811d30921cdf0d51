"""The simulated gripper (PyBullet): a floating 2F-140 moved by a fixed constraint; its URDF is
written from `shared.geometry.gripper.GripperConfig`."""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from pathlib import Path

import numpy as np

from scenarios.bullet import pybullet
from scenarios.ycb import cache_dir
from shared.base.files import atomic_write_text
from shared.geometry import Pose
from shared.geometry.gripper import GripperConfig


def urdf_text(cfg: GripperConfig) -> str:
    """The gripper's URDF: a palm (base link, origin = TCP) and two prismatic fingers."""
    px, py, pz = cfg.palm_size
    pad = f"{cfg.pad_thickness} {cfg.pad_width} {cfg.pad_length}"

    def box(size: str, xyz: str, material: str, rgba: str) -> str:
        geom = f'<origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry>'
        return f'<visual>{geom}<material name="{material}"><color rgba="{rgba}"/></material></visual><collision>{geom}</collision>'

    def inertial(mass: float) -> str:
        i = mass * 1e-3
        return f'<inertial><origin xyz="0 0 0"/><mass value="{mass}"/><inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>'

    def finger(name: str, sign: int) -> str:
        xyz = f"{sign * cfg.pad_thickness / 2} 0 {cfg.pad_centre_z}"
        return (
            f'<link name="{name}">{inertial(cfg.finger_mass)}{box(pad, xyz, "pad", "0.15 0.15 0.15 1")}</link>'
            f'<joint name="{name}_joint" type="prismatic"><parent link="palm"/><child link="{name}"/>'
            f'<origin xyz="0 0 0"/><axis xyz="{sign} 0 0"/>'
            f'<limit lower="0" upper="{cfg.stroke / 2}" effort="{cfg.grip_force}" velocity="{cfg.finger_speed}"/></joint>'
        )

    palm = box(f"{px} {py} {pz}", f"0 0 {cfg.palm_centre_z}", "housing", "0.25 0.25 0.28 1")
    return (
        '<?xml version="1.0"?>\n<robot name="fedgrasp_2f140">'
        f'<link name="palm">{inertial(cfg.palm_mass)}{palm}</link>'
        f"{finger('finger_pos', 1)}{finger('finger_neg', -1)}</robot>\n"
    )


def urdf_path(cfg: GripperConfig) -> Path:
    """The URDF for `cfg`, written once into the cache (keyed by the config)."""
    text = urdf_text(cfg)
    key = hashlib.sha1(repr(sorted(asdict(cfg).items())).encode()).hexdigest()[:12]
    path = cache_dir() / "gripper" / f"2f140-{key}.urdf"
    if not path.exists():
        atomic_write_text(path, text)
    return path


PARK_POSITION = np.array([0.0, 0.0, 5.0])  # far above the scene, outside every camera's view


class Gripper:
    """The gripper body in one PyBullet client, held by a fixed constraint at a commanded TCP pose."""

    FINGER_JOINTS = (0, 1)

    def __init__(self, p, cfg: GripperConfig = GripperConfig()):
        self.p = p
        self.cfg = cfg
        self.body = p.loadURDF(str(urdf_path(cfg)), basePosition=PARK_POSITION.tolist())
        for link in (-1, *self.FINGER_JOINTS):
            p.changeDynamics(self.body, link, lateralFriction=cfg.pad_friction, spinningFriction=0.01)
        self.constraint = p.createConstraint(
            self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], PARK_POSITION.tolist()
        )
        self.park()

    def teleport(self, pose: Pose) -> None:
        self.p.resetBasePositionAndOrientation(self.body, pose.position.tolist(), pose.quaternion.tolist())
        self.p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        self.command(pose)

    def command(self, pose: Pose, max_force: float = 500.0) -> None:
        self.p.changeConstraint(
            self.constraint,
            jointChildPivot=pose.position.tolist(),
            jointChildFrameOrientation=pose.quaternion.tolist(),
            maxForce=max_force,
        )

    def tcp(self) -> Pose:
        pos, orn = self.p.getBasePositionAndOrientation(self.body)
        return Pose(np.array(pos), np.array(orn))

    def set_opening(self, width: float) -> None:
        """Put both fingers at half `width` instantly (no physics) and hold them there."""
        half = float(np.clip(width / 2, 0.0, self.cfg.stroke / 2))
        for j in self.FINGER_JOINTS:
            self.p.resetJointState(self.body, j, half)
        self.drive_fingers(half)

    def drive_fingers(self, half_width: float) -> None:
        for j in self.FINGER_JOINTS:
            self.p.setJointMotorControl2(
                self.body,
                j,
                pybullet.POSITION_CONTROL,
                targetPosition=half_width,
                force=self.cfg.grip_force,
                maxVelocity=self.cfg.finger_speed,
            )

    def opening(self) -> float:
        return sum(self.p.getJointState(self.body, j)[0] for j in self.FINGER_JOINTS)

    def finger_velocity(self) -> float:
        return max(abs(self.p.getJointState(self.body, j)[1]) for j in self.FINGER_JOINTS)

    def contacts(self) -> list:
        return list(self.p.getContactPoints(bodyA=self.body))

    def touching(self, body: int) -> set[int]:
        """Links of the gripper (-1 palm, 0 / 1 fingers) in contact with `body`."""
        return {c[3] for c in self.p.getContactPoints(bodyA=self.body, bodyB=body)}

    def park(self) -> None:
        self.set_opening(self.cfg.stroke)
        self.teleport(Pose(PARK_POSITION, np.array([0.0, 0.0, 0.0, 1.0])))
