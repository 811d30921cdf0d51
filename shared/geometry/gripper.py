"""A floating parallel-jaw gripper modelled on the Robotiq 2F-140, moved by a fixed constraint:
its dimensions (plain data; the PyBullet body is `scenarios.gripper`).

Frames: the gripper's base frame is the tool centre point (TCP). +z is the approach direction
(from the palm towards the fingertips), +x the closing axis (the fingers move along it), +y
along the finger width. The URDF is written from `GripperConfig`, whose numbers come from the
2F-140's published data: 140 mm stroke, 10-125 N grip force, up to 250 mm/s closing speed,
about 1 kg. The finger-pad and housing sizes are approximations of its drawings (a pad about
27 mm wide and 60 mm long, a housing about 17 x 6 cm across); the TCP sits 20 mm behind the
fingertips, between the pads.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GripperConfig:
    stroke: float = 0.140  # maximum opening between the pads (m)
    pad_length: float = 0.060  # along z
    pad_width: float = 0.027  # along y
    pad_thickness: float = 0.012  # along x
    tip_offset: float = 0.020  # fingertips lie this far beyond the TCP along +z
    palm_size: tuple[float, float, float] = (0.17, 0.06, 0.06)
    palm_mass: float = 0.90
    finger_mass: float = 0.05
    grip_force: float = 60.0  # N per finger (datasheet range 10-125 N)
    finger_speed: float = 0.10  # m/s per finger
    pad_friction: float = 1.5

    @property
    def pad_centre_z(self) -> float:
        return self.tip_offset - self.pad_length / 2

    @property
    def palm_centre_z(self) -> float:
        return self.tip_offset - self.pad_length - self.palm_size[2] / 2
