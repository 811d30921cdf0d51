"""Rendered pixels agree with the pinhole model: known points and the table plane."""

import numpy as np
import pytest

from scenarios import cameras
from scenarios.cameras import (
    SPHERE_RADIUS,
    TEST_SOURCE_VIEWS,
    TEST_TARGET_VIEWS,
    ViewSpec,
    random_views,
    real_robot_views,
)
from scenarios.prisms import PrismSpec, centred, shape_parts
from scenarios.renderer import Light, Renderer
from scenarios.world import TABLE_ID, World
from shared.base.errors import UserError
from shared.geometry import CameraIntrinsics, Pose, look_at, project_points

LIGHT = Light(direction=(0.3, 0.2, 0.93))


@pytest.fixture()
def world():
    w = World()
    yield w
    w.close()


def plane_depth(intr, pose, u, v, height=0.0):
    """Depth (along the optical axis) where the ray through pixel centre (u, v) meets z = height."""
    ray_world = pose.rotation @ np.stack(
        [(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=float)]
    )
    return (height - pose.position[2]) / ray_world[2]


def test_known_point_projects_onto_its_pixel_with_matching_depth(world):
    block = PrismSpec("block", "red", centred(shape_parts("block", 0.06, 0.03, 0.03, 0.04)))
    obj = world.add_prism(block, Pose(np.array([0.05, -0.03, 0.02]), np.array([0, 0, 0, 1.0])))
    intr = CameraIntrinsics.d415(160, 120)
    for polar, azimuth in [(45.0, -120.0), (30.0, 40.0), (60.0, 150.0)]:
        pose = ViewSpec(polar, azimuth, "x").pose()
        rgb, depth, ids = Renderer(world).render(intr, pose, LIGHT)
        top_centre = np.array([[0.05, -0.03, 0.04]])
        (u, v), _ = (a[0] for a in project_points(top_centre, pose, intr))
        i, j = int(round(v)), int(round(u))
        assert ids[i, j] == obj.index + 1
        assert tuple(rgb[i, j]) != tuple(rgb[0, 0])
        # depth at that pixel: its centre ray meets the block's top face z = 0.04
        assert depth[i, j] == pytest.approx(plane_depth(intr, pose, u=j, v=i, height=0.04), abs=1e-3)


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
def test_table_depth_matches_ray_plane_intersection(renderer):
    """Every table pixel's depth equals the analytic distance to the plane z = 0 (rolled camera)."""
    try:
        world = World(renderer=renderer)
    except UserError as e:
        pytest.skip(f"renderer {renderer} unavailable here: {e}")
    intr = CameraIntrinsics.d415(80, 60)
    pose = look_at(np.array([0.4, 0.3, 0.5]), np.zeros(3), up=np.array([0.3, -0.8, 0.5]))
    _, depth, ids = Renderer(world).render(intr, pose, LIGHT)
    world.close()
    v, u = np.nonzero(ids == TABLE_ID)
    assert len(u) > 0.5 * intr.width * intr.height
    err = np.abs(depth[v, u] - plane_depth(intr, pose, u, v))
    assert np.median(err) < 5e-4 and err.max() < 3e-3
    assert np.all(depth[ids == 0] == 0.0)  # background: no surface


def test_training_views_sample_the_sphere_band():
    views = random_views(np.random.default_rng(0), 500)
    polar = np.array([v.polar for v in views])
    azimuth = np.array([v.azimuth for v in views])
    assert polar.min() >= 30 and polar.max() <= 60 and azimuth.min() >= -150 and azimuth.max() <= 150
    assert polar.max() - polar.min() > 25 and azimuth.max() - azimuth.min() > 280
    for v in views[:20]:
        pose = v.pose()
        assert np.isclose(np.linalg.norm(pose.position), SPHERE_RADIUS)
        assert np.allclose(np.cross(pose.rotation[:, 2], -pose.position), 0, atol=1e-9)  # looks at the centre


def test_fixed_views_are_table_3_2_and_the_real_robot_poses():
    views = cameras.test_views()
    assert [(v.polar, v.azimuth) for v in views] == list(TEST_SOURCE_VIEWS + TEST_TARGET_VIEWS)
    assert [v.label for v in views] == ["source"] * 3 + ["target"] * 6
    assert TEST_TARGET_VIEWS[1] == (37.5, -60.0)
    assert [(v.azimuth, v.polar) for v in real_robot_views()] == [(-80.0, 45.0), (40.0, 30.0), (160.0, 45.0)]
