"""Camera viewpoints: random training views on the 0.8 m sphere, the thesis's fixed views."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import Pose, spherical_camera_pose

SPHERE_RADIUS = 0.8
TRAIN_POLAR_DEG = (30.0, 60.0)
TRAIN_AZIMUTH_DEG = (-150.0, 150.0)
WORKSPACE_CENTRE = np.zeros(3)  # cameras look at the workspace origin (centre of the table top)

# Thesis table 3.2: (polar, azimuth) in degrees.
TEST_SOURCE_VIEWS = ((45.0, -120.0), (45.0, 0.0), (45.0, 120.0))
TEST_TARGET_VIEWS = ((55.0, -120.0), (37.5, -60.0), (40.0, 0.0), (60.0, 30.0), (45.0, 90.0), (30.0, 110.0))
# Thesis 3.3.4: the real robot's three observation poses (it lists them as azimuth/polar).
REAL_ROBOT_VIEWS = ((45.0, -80.0), (30.0, 40.0), (45.0, 160.0))


@dataclass(frozen=True)
class ViewSpec:
    polar: float  # degrees from +z
    azimuth: float  # degrees from +x about +z
    label: str  # "random", "source", "target" or "real"

    def pose(self) -> Pose:
        return spherical_camera_pose(SPHERE_RADIUS, self.polar, self.azimuth, WORKSPACE_CENTRE)

    def to_record(self) -> dict:
        return {"polar": self.polar, "azimuth": self.azimuth, "label": self.label}


def random_views(rng: np.random.Generator, n: int) -> list[ViewSpec]:
    polar = rng.uniform(*TRAIN_POLAR_DEG, size=n)
    azimuth = rng.uniform(*TRAIN_AZIMUTH_DEG, size=n)
    return [ViewSpec(float(p), float(a), "random") for p, a in zip(polar, azimuth)]


def test_views() -> list[ViewSpec]:
    """The 3 source views, then the 6 target views of thesis table 3.2."""
    return [ViewSpec(p, a, "source") for p, a in TEST_SOURCE_VIEWS] + [
        ViewSpec(p, a, "target") for p, a in TEST_TARGET_VIEWS
    ]


def real_robot_views() -> list[ViewSpec]:
    return [ViewSpec(p, a, "real") for p, a in REAL_ROBOT_VIEWS]
