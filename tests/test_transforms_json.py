"""Scenes to and from nerfstudio / instant-ngp `transforms.json`: the OpenGL camera axes and the
half-pixel shift checked by projecting known points both ways and by back-projecting the exported
depth of table pixels onto the table plane (z = 0); the reader's refusals are one line."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from shared.base.errors import UserError
from shared.commands import main as fedgrasp
from shared.dataset import DatasetReader
from shared.dataset.transforms_json import read_transforms

TABLE_ID = 255


def export(datasets, tmp_path, scenario="prism-simple", scene=1):
    from scenarios.cli import main as scenarios

    out = tmp_path / "ns"
    assert scenarios(["export", str(datasets[scenario]), "--scene", str(scene), "--out", str(out)]) == 0
    return out, DatasetReader(datasets[scenario]).scene(scene).views


def nerfstudio_pixel(meta: dict, frame: dict, world: np.ndarray) -> np.ndarray:
    """Where nerfstudio's convention puts world points (N, 3): camera-to-world in OpenGL axes,
    x = (u - cx) / fl_x, y = -(v - cy) / fl_y, looking along -z, pixel centres at +0.5."""
    c2w = np.array(frame["transform_matrix"])
    cam = (np.linalg.inv(c2w) @ np.c_[world, np.ones(len(world))].T).T[:, :3]
    u = meta["fl_x"] * cam[:, 0] / -cam[:, 2] + meta["cx"]
    v = -meta["fl_y"] * cam[:, 1] / -cam[:, 2] + meta["cy"]
    return np.c_[u, v]


def test_known_points_project_to_the_same_pixels_both_ways(datasets, tmp_path):
    out, views = export(datasets, tmp_path)
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "PINHOLE" and len(meta["frames"]) == len(views)
    rng = np.random.default_rng(0)
    world = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.2], size=(50, 3))
    for view, frame in zip(views, meta["frames"], strict=True):
        cam = view.world_from_camera.inverse().matrix() @ np.c_[world, np.ones(len(world))].T
        ours = (view.intrinsics.K @ cam[:3]).T
        ours = ours[:, :2] / ours[:, 2:]
        theirs = nerfstudio_pixel(meta, frame, world)
        assert np.abs(theirs - (ours + 0.5)).max() < 1e-6  # the same point, half a pixel apart by convention
    back = read_transforms(out / "transforms.json")  # and back: our K and extrinsics again
    for view, frame in zip(views, back, strict=True):
        assert np.abs(frame.K - view.intrinsics.K).max() < 1e-9
        assert np.abs(frame.world_to_camera - view.world_from_camera.inverse().matrix()).max() < 1e-9
        assert (frame.width, frame.height) == (view.intrinsics.width, view.intrinsics.height)


def test_exported_depth_of_table_pixels_lands_on_the_table(datasets, tmp_path):
    out, views = export(datasets, tmp_path)
    meta = json.loads((out / "transforms.json").read_text())
    for view, frame in zip(views, meta["frames"], strict=True):
        rgb = cv2.cvtColor(cv2.imread(str(out / frame["file_path"])), cv2.COLOR_BGR2RGB)
        assert np.array_equal(rgb, view.rgb)
        units = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        i, j = np.nonzero(view.ids == TABLE_ID)
        z = units[i, j].astype(np.float64) * meta["depth_unit_scale_factor"]
        # nerfstudio's ray through pixel (i, j): its centre at (j + 0.5, i + 0.5), z-depth along -z
        direction = np.c_[
            (j + 0.5 - meta["cx"]) / meta["fl_x"], -(i + 0.5 - meta["cy"]) / meta["fl_y"], -np.ones(len(i))
        ]
        points = (np.array(frame["transform_matrix"]) @ np.c_[direction * z[:, None], np.ones(len(i))].T).T
        assert np.abs(points[:, 2]).max() < 5e-4  # on z = 0 (measured: 0.05 mm at most; 5.8 mm half a pixel off)


@pytest.mark.parametrize(
    "change, words",
    [
        ({"camera_model": "OPENCV_FISHEYE"}, ["OPENCV_FISHEYE", "not a pinhole"]),
        ({"k1": 0.1}, ["k1", "undistort"]),
        ({"fl_x": None}, ["missing intrinsics", "fl_x"]),
        ({"w": None}, ["missing intrinsics", "w and h"]),
    ],
)
def test_a_camera_plan_cannot_take_is_one_line(datasets, tmp_path, capsys, change, words):
    out, _ = export(datasets, tmp_path)
    meta = json.loads((out / "transforms.json").read_text())
    for key, value in change.items():
        if value is None:
            meta.pop(key)
        else:
            meta[key] = value
    (out / "transforms.json").write_text(json.dumps(meta))
    capsys.readouterr()
    with pytest.raises(UserError) as e:
        read_transforms(out / "transforms.json")
    for word in words:
        assert word in str(e.value)
    code = fedgrasp(
        ["plan", "--grasp-model", "m.safetensors", "--transforms", str(out / "transforms.json")]
        + ["--out", str(tmp_path / "p.json")]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and words[0] in err and not (tmp_path / "p.json").exists()


def test_export_refuses_a_missing_scene_and_a_full_folder(datasets, tmp_path, capsys):
    from scenarios.cli import main as scenarios

    assert scenarios(["export", str(datasets["prism-simple"]), "--scene", "99", "--out", str(tmp_path / "x")]) == 2
    assert "99" in capsys.readouterr().err and not (tmp_path / "x").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    assert scenarios(["export", str(datasets["prism-simple"]), "--out", str(tmp_path / "full")]) == 2
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine" and len(list((tmp_path / "full").iterdir())) == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no half-written folder left


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header says width x height pixels, with one row of data: decoding it would first
    allocate the whole image, reading its header costs nothing."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    row = zlib.compress(b"\0" + b"\0" * 3 * width)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", row) + chunk(b"IEND", b"")


def leads_out(out, meta):
    outside = out.parent / "outside.png"
    outside.write_bytes((out / meta["frames"][0]["file_path"]).read_bytes())
    return outside


@pytest.mark.parametrize(
    "case, words",
    [
        ("absolute", ["file_path", "is not inside the transforms.json's folder"]),
        ("dotdot", ["file_path", "'../outside.png' is not inside"]),
        ("symlink", ["file_path", "is not inside"]),
        ("depth", ["depth_file_path", "is not inside"]),
        ("many frames", ["257 frames; at most 256"]),
        ("large frame", ["5000x5000 pixels; at most 16777216 a frame"]),
        ("many pixels", ["more than 67108864 pixels in all"]),
        ("header", ["is 8000x8000 pixels but its calibration entry says"]),
    ],
)
def test_a_transforms_json_reads_only_its_own_folder_and_at_most_so_many_pixels(
    datasets, tmp_path, capsys, case, words
):
    out, _ = export(datasets, tmp_path)
    meta = json.loads((out / "transforms.json").read_text())
    first = meta["frames"][0]
    if case == "absolute":
        first["file_path"] = str(leads_out(out, meta))
    elif case == "dotdot":
        leads_out(out, meta)
        first["file_path"] = "../outside.png"
    elif case == "symlink":
        (out / "images" / "link.png").symlink_to(leads_out(out, meta))
        first["file_path"] = "images/link.png"
    elif case == "depth":
        first["depth_file_path"] = "../../" + first["depth_file_path"]
    elif case == "many frames":
        meta["frames"] = [first] * 257
    elif case == "large frame":
        meta["w"] = meta["h"] = 5000
    elif case == "many pixels":
        meta["w"] = meta["h"] = 4096  # 2**24 a frame, 5 frames
        meta["frames"] = [first] * 5
    elif case == "header":
        (out / first["file_path"]).write_bytes(png_claiming(8000, 8000))
    (out / "transforms.json").write_text(json.dumps(meta))
    capsys.readouterr()
    code = fedgrasp(
        ["plan", "--grasp-model", "m.safetensors", "--transforms", str(out / "transforms.json")]
        + ["--out", str(tmp_path / "p.json")]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert all(w in err for w in words), err
