"""Support Pose Decomposition: the 42 queries, their exact gripper-frame layout, SE(3) equivariance."""

import math

import pytest
import torch

from shared.geometry.gripper import GripperConfig
from shared.grasp.poses import (
    axis_angle_to_quat,
    quat_multiply,
    quat_to_matrix,
    random_quaternions,
)
from shared.grasp.spd import SupportPoseGeometry, decompose

DT = torch.float64


def expected_identity_queries():
    """The thesis's layout written out by hand: 2 palm axes, then the +x fingers, then the -x fingers."""
    points, dirs = [], []
    ks = range(-3, 4)
    for y in (0.015, -0.015):  # palm axes along +z
        for k in ks:
            points.append((0.0, y, k * 0.005)), dirs.append((0.0, 0.0, 1.0))
    for x, inward in ((0.02, -1.0), (-0.02, 1.0)):  # finger axes, z rotated to point at the centre
        for y in (0.015, -0.015):
            for k in ks:
                points.append((x + inward * k * 0.005, y, 0.0125)), dirs.append((inward, 0.0, 0.0))
    return torch.tensor(points, dtype=DT), torch.tensor(dirs, dtype=DT)


def test_forty_two_queries_of_any_batch_shape():
    g = SupportPoseGeometry()
    assert g.num_poses == 42
    pos, z = g.support_frames(DT)
    assert pos.shape == (42, 3) and z.shape == (42, 3)
    q = random_quaternions(10, torch.Generator().manual_seed(0), DT).reshape(2, 5, 4)
    points, dirs = decompose(torch.zeros(2, 5, 3, dtype=DT), q, g)
    assert points.shape == (2, 5, 42, 3) and dirs.shape == (2, 5, 42, 3)
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(2, 5, 42, dtype=DT))


def test_identity_pose_gives_the_hand_computed_layout():
    want_points, want_dirs = expected_identity_queries()
    points, dirs = decompose(torch.zeros(3, dtype=DT), torch.tensor([0, 0, 0, 1.0], dtype=DT))
    assert torch.allclose(points, want_points, atol=1e-15)
    assert torch.allclose(dirs, want_dirs, atol=1e-15)
    # spot checks from the brief: palm point (0, -0.015, -0.015); +x finger, k = 3 -> x = 0.005
    assert torch.allclose(points[7], torch.tensor([0, -0.015, -0.015], dtype=DT))
    assert torch.allclose(points[20], torch.tensor([0.005, 0.015, 0.0125], dtype=DT))
    assert torch.allclose(dirs[20], torch.tensor([-1.0, 0, 0], dtype=DT))


def test_translated_and_rotated_pose_by_hand():
    # 90 deg about z: gripper x -> world y, gripper y -> world -x
    q = torch.tensor([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], dtype=DT)
    points, dirs = decompose(torch.tensor([0.1, 0.2, 0.05], dtype=DT), q)
    assert torch.allclose(points[14], torch.tensor([0.1 - 0.015, 0.2 + 0.035, 0.05 + 0.0125], dtype=DT))  # +x, +y, k=-3
    assert torch.allclose(dirs[14], torch.tensor([0, -1.0, 0], dtype=DT), atol=1e-15)


def test_quaternion_sign_and_scale_do_not_matter():
    q = random_quaternions(4, torch.Generator().manual_seed(1), DT)
    p = torch.rand(4, 3, dtype=DT)
    a = decompose(p, q)
    for other in (-q, 3.0 * q):
        b = decompose(p, other)
        assert torch.allclose(a[0], b[0]) and torch.allclose(a[1], b[1])


def test_decomposition_is_se3_equivariant():
    gen = torch.Generator().manual_seed(2)
    p, q = torch.rand(6, 3, dtype=DT, generator=gen), random_quaternions(6, gen, DT)
    qT, tT = random_quaternions(1, gen, DT)[0], torch.randn(3, dtype=DT, generator=gen)
    RT = quat_to_matrix(qT)
    points, dirs = decompose(p, q)
    moved_points, moved_dirs = decompose(p @ RT.T + tT, quat_multiply(qT.expand(6, 4), q))
    assert torch.allclose(moved_points, points @ RT.T + tT, atol=1e-12)
    assert torch.allclose(moved_dirs, dirs @ RT.T, atol=1e-12)


def test_decompose_passes_gradcheck():
    gen = torch.Generator().manual_seed(3)
    p = torch.rand(2, 3, dtype=DT, generator=gen).requires_grad_(True)
    q = quat_multiply(
        axis_angle_to_quat(torch.randn(2, 3, dtype=DT, generator=gen)), torch.tensor([0, 0, 0, 1.0], dtype=DT)
    ).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, q: decompose(p, q), (p, q))


def test_geometry_follows_the_gripper():
    default = SupportPoseGeometry.for_gripper(GripperConfig())
    thesis = SupportPoseGeometry()
    for name in ("palm_y", "finger_x", "finger_y", "finger_z", "spacing"):
        assert getattr(default, name) == pytest.approx(getattr(thesis, name))
    wide = SupportPoseGeometry.for_gripper(GripperConfig(tip_offset=0.03, pad_width=0.041))
    assert wide.finger_z == pytest.approx(0.0225)
    assert wide.palm_y == pytest.approx(0.02) and wide.finger_y == pytest.approx(0.02)
    points, _ = decompose(torch.zeros(3, dtype=DT), torch.tensor([0, 0, 0, 1.0], dtype=DT), wide)
    assert torch.allclose(points[14], torch.tensor([0.035, 0.02, 0.0225], dtype=DT))
