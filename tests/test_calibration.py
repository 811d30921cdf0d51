"""Calibrated real-robot observations: round trip, projection and every input mistake."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from shared.base.errors import UserError
from shared.geometry.camera import CameraIntrinsics, look_at
from shared.grasp.calibration import (
    CameraCalibration,
    load_calibration,
    load_observation,
    save_calibration,
)

W, H = 40, 30
TARGET = np.array([0.02, -0.01, 0.05])
EYES = [np.array([0.5, 0.0, 0.5]), np.array([-0.3, 0.4, 0.6])]


def write_rgb(path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture
def scene(tmp_path):
    """Two images (a red pixel at row 3, column 5 of the first) and their calibration file."""
    intrinsics = CameraIntrinsics(W, H, fx=50.0, fy=55.0, cx=19.5, cy=14.5)
    rng = np.random.default_rng(0)
    paths, rgbs, cameras = [], [], []
    for i, eye in enumerate(EYES):
        rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        if i == 0:
            rgb[3, 5] = (255, 0, 0)
        path = tmp_path / f"view{i}.png"
        write_rgb(path, rgb)
        paths.append(path)
        rgbs.append(rgb)
        cameras.append(CameraCalibration.from_geometry(path.name, intrinsics, look_at(eye, TARGET)))
    calib = tmp_path / "calibration.json"
    save_calibration(calib, cameras[::-1])  # entry order differs from image order: matched by name
    return paths, rgbs, calib, intrinsics


def project(obs, view: int, point: np.ndarray) -> np.ndarray:
    x = obs.camera_from_world[view] @ torch.tensor([*point, 1.0], dtype=torch.float32)
    assert x[2] > 0  # in front of the camera
    uv = obs.K[view] @ (x[:3] / x[2])
    return uv[:2].numpy()


def test_round_trip_images_and_geometry(scene):
    paths, rgbs, calib, _ = scene
    obs = load_observation(paths, calib)
    assert obs.images.shape == (2, 3, H, W) and obs.images.dtype == torch.float32
    assert obs.K.shape == (2, 3, 3) and obs.K.dtype == torch.float32
    assert obs.camera_from_world.shape == (2, 4, 4) and obs.camera_from_world.dtype == torch.float32
    assert obs.names == ("view0.png", "view1.png") and obs.num_views == 2 and (obs.height, obs.width) == (H, W)
    for v in range(2):
        expected = torch.from_numpy(rgbs[v]).permute(2, 0, 1).float() / 255
        assert torch.allclose(obs.images[v], expected)
    assert torch.equal(obs.images[0, :, 3, 5], torch.tensor([1.0, 0.0, 0.0]))  # RGB, not BGR
    assert float(obs.images.min()) >= 0.0 and float(obs.images.max()) <= 1.0


def test_projection_with_loaded_calibration_lands_on_the_expected_pixel(scene):
    paths, _, calib, intr = scene
    obs = load_observation(paths, calib)
    for v, eye in enumerate(EYES):
        # look_at aims the optical axis at TARGET: it projects onto the principal point.
        assert np.allclose(project(obs, v, TARGET), [intr.cx, intr.cy], atol=1e-3)
        # A point 0.1 m further along the axis and 0.01 m to the camera's right (its +x) ...
        axis = (TARGET - eye) / np.linalg.norm(TARGET - eye)
        right = np.cross(axis, [0.0, 0.0, 1.0])  # look_at's +x: perpendicular to the axis and world z
        right /= np.linalg.norm(right)
        depth = np.linalg.norm(TARGET - eye) + 0.1
        point = eye + depth * axis + 0.01 * right
        # ... lands fx * 0.01 / depth pixels right of the centre, in the same row.
        expected = [intr.cx + intr.fx * 0.01 / depth, intr.cy]
        assert np.allclose(project(obs, v, point), expected, atol=1e-3)
        # The camera sits where it was placed: camera_from_world maps the eye to the origin.
        origin = obs.camera_from_world[v] @ torch.tensor([*eye, 1.0], dtype=torch.float32)
        assert torch.allclose(origin[:3], torch.zeros(3), atol=1e-5)


def test_saved_file_has_the_documented_layout(scene):
    _, _, calib, intr = scene
    data = json.loads(calib.read_text())
    entry = data["cameras"][0]
    assert set(entry) == {"image", "width", "height", "K", "world_to_camera"}
    assert entry["image"] == "view1.png" and (entry["width"], entry["height"]) == (W, H)
    assert np.allclose(entry["K"], intr.K)
    assert set(load_calibration(calib)) == {"view0.png", "view1.png"}


def edit(calib, change) -> None:
    data = json.loads(calib.read_text())
    change(data["cameras"][[c["image"] for c in data["cameras"]].index("view0.png")])
    calib.write_text(json.dumps(data))


def set_key(key, value):
    return lambda entry: entry.__setitem__(key, value)


def drop_key(key):
    return lambda entry: entry.pop(key)


def perturb_rotation(entry):
    entry["world_to_camera"][0][0] += 0.01


def reflect(entry):
    entry["world_to_camera"][0] = [-x for x in entry["world_to_camera"][0][:3]] + [entry["world_to_camera"][0][3]]


def bad_last_row_T(entry):
    entry["world_to_camera"][3] = [0, 0, 0.5, 1]


def bad_last_row_K(entry):
    entry["K"][2] = [0, 0.1, 1]


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (drop_key("K"), ["missing key", "K", "view0.png"]),
        (drop_key("world_to_camera"), ["missing key", "world_to_camera"]),
        (set_key("K", [[1, 0, 0], [0, 1, 0]]), ["K", "3x3"]),
        (set_key("width", "40"), ["width", "positive integer"]),
        (set_key("width", W + 1), ["view0.png", f"{W}x{H}", f"{W + 1}x{H}"]),
        (set_key("height", H - 2), ["view0.png", f"{W}x{H - 2}"]),
        (perturb_rotation, ["not orthonormal"]),
        (reflect, ["determinant", "+1"]),
        (bad_last_row_T, ["last row", "world_to_camera", "[0, 0, 0, 1]"]),
        (bad_last_row_K, ["last row", "K", "[0, 0, 1]"]),
        (set_key("image", "other.png"), ["no camera entry", "view0.png", "other.png"]),
    ],
)
def test_bad_calibration_entries(scene, change, words):
    paths, _, calib, _ = scene
    edit(calib, change)
    with pytest.raises(UserError) as e:
        load_observation(paths, calib)
    message = str(e.value)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_small_rotation_noise_is_accepted(scene):
    paths, _, calib, _ = scene
    edit(calib, lambda entry: entry["world_to_camera"][0].__setitem__(0, entry["world_to_camera"][0][0] + 2e-4))
    assert load_observation(paths, calib).num_views == 2


def test_missing_calibration_file(scene, tmp_path):
    paths, *_ = scene
    with pytest.raises(UserError, match="calibration file not found"):
        load_observation(paths, tmp_path / "nope.json")


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('{"cameras": [', "not valid JSON"),
        ("[1, 2]", '"cameras"'),
        ('{"cameras": [3]}', "cameras[0]"),
    ],
)
def test_bad_json(scene, text, words):
    paths, _, calib, _ = scene
    calib.write_text(text)
    with pytest.raises(UserError, match=words.replace("[", r"\[")):
        load_observation(paths, calib)


def test_images_of_different_sizes(scene, tmp_path):
    paths, _, calib, intr = scene
    small = tmp_path / "small.png"
    write_rgb(small, np.zeros((H // 2, W // 2, 3), dtype=np.uint8))
    cameras = list(load_calibration(calib).values())
    half = CameraIntrinsics(W // 2, H // 2, 25.0, 27.5, 9.5, 7.0)
    cameras.append(CameraCalibration.from_geometry("small.png", half, look_at(EYES[0], TARGET)))
    save_calibration(calib, cameras)
    with pytest.raises(UserError, match="differ in size"):
        load_observation([paths[0], small], calib)


def test_unreadable_and_missing_images(scene):
    paths, _, calib, _ = scene
    paths[1].write_bytes(b"this is not a png")
    with pytest.raises(UserError, match="cannot read image"):
        load_observation(paths, calib)
    paths[1].unlink()
    with pytest.raises(UserError, match="image not found"):
        load_observation(paths, calib)


def test_no_images_and_duplicate_names(scene, tmp_path):
    paths, _, calib, _ = scene
    with pytest.raises(UserError, match="no images"):
        load_observation([], calib)
    other = tmp_path / "sub"
    other.mkdir()
    (other / "view0.png").write_bytes(paths[0].read_bytes())
    with pytest.raises(UserError, match="unique"):
        load_observation([paths[0], other / "view0.png"], calib)


def test_duplicate_entries(scene):
    paths, _, calib, _ = scene
    data = json.loads(calib.read_text())
    data["cameras"].append(data["cameras"][0])
    calib.write_text(json.dumps(data))
    with pytest.raises(UserError, match="more than one camera entry"):
        load_observation(paths, calib)
