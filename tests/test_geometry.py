import numpy as np
import pytest

from shared.geometry import (
    CameraIntrinsics,
    Pose,
    look_at,
    project_points,
    spherical_camera_pose,
)
from shared.geometry.camera import linearize_depth, opengl_view
from shared.geometry.transforms import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_angle,
    quat_multiply,
    quat_slerp,
    quat_to_matrix,
    random_quaternion,
)


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = random_quaternion(rng)
        assert np.allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-10)
        R = quat_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_quaternion_product_is_rotation_composition():
    rng = np.random.default_rng(1)
    a, b = random_quaternion(rng), random_quaternion(rng)
    assert np.allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)


def test_axis_angle_and_slerp():
    q = axis_angle_to_quat([0, 0, 1], np.pi / 2)
    assert np.allclose(quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    half = quat_slerp(np.array([0, 0, 0, 1.0]), q, 0.5)
    assert np.isclose(quat_angle(half, np.array([0, 0, 0, 1.0])), np.pi / 4)


def test_pose_composition_and_inverse():
    rng = np.random.default_rng(2)
    a = Pose(rng.normal(size=3), random_quaternion(rng))
    b = Pose(rng.normal(size=3), random_quaternion(rng))
    assert np.allclose((a * b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
    assert np.allclose((a * a.inverse()).matrix(), np.eye(4), atol=1e-12)


def test_look_at_is_opencv_convention():
    pose = look_at(np.array([1.0, 0.0, 0.0]), np.zeros(3))
    R = pose.rotation
    assert np.allclose(R[:, 2], [-1, 0, 0])  # +z forward, towards the target
    assert np.allclose(R[:, 1], [0, 0, -1])  # +y down in the image
    assert np.allclose(R[:, 0], [0, 1, 0])  # +x right: looking along -x with z up, right is +y


def test_projection_of_known_points():
    intr = CameraIntrinsics(640, 480, 600.0, 500.0, 320.0, 240.0)
    # 2 m above the origin looking straight down, image up = world +y: image x = world +x.
    pose = look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    uv, z = project_points(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.2, 0.0]]), pose, intr)
    assert np.allclose(z, 2.0)
    assert np.allclose(uv, [[320.0, 240.0], [320.0 + 600.0 * 0.1 / 2.0, 240.0], [320.0, 240.0 - 500.0 * 0.2 / 2.0]])


def test_d415_intrinsics_scale_with_resolution():
    full, tiny = CameraIntrinsics.d415(640, 480), CameraIntrinsics.d415(80, 60)
    assert full.fx == pytest.approx(615.0) and tiny.fx == pytest.approx(615.0 / 8)
    assert (tiny.cx, tiny.cy) == (39.5, 29.5)


def test_opengl_matrices_match_pinhole_projection():
    """A point through PyBullet's view/projection matrices lands on the pixel K predicts."""
    intr = CameraIntrinsics.d415(160, 120)
    pose = spherical_camera_pose(0.8, 50.0, 35.0)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.2, 0.2, size=(20, 3))
    uv, z = project_points(pts, pose, intr)
    near, far = 0.05, 3.0
    clip = (intr.opengl_projection(near, far) @ opengl_view(pose) @ np.c_[pts, np.ones(20)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    u_gl = (ndc[:, 0] + 1) / 2 * intr.width - 0.5  # pixel-centre convention of OpenCV
    v_gl = (1 - ndc[:, 1]) / 2 * intr.height - 0.5
    assert np.allclose(np.c_[u_gl, v_gl], uv, atol=1e-9)
    zbuf = (ndc[:, 2] + 1) / 2
    assert np.allclose(linearize_depth(zbuf, near, far), z, rtol=1e-5)


def test_spherical_camera_looks_at_centre():
    pose = spherical_camera_pose(0.8, 45.0, -120.0)
    assert np.isclose(np.linalg.norm(pose.position), 0.8)
    assert np.isclose(np.degrees(np.arccos(pose.position[2] / 0.8)), 45.0)
    assert np.isclose(np.degrees(np.arctan2(pose.position[1], pose.position[0])), -120.0)
    assert np.allclose(pose.rotation[:, 2], -pose.position / 0.8)
