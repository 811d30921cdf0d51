"""MCAP dataset: exact round trips, random access, Foxglove schemas, atomic writes, bad files."""

import json
import pickle

import numpy as np
import pytest
from mcap.reader import make_reader

from shared.base.errors import UserError
from shared.dataset import (
    CameraView,
    DatasetReader,
    DatasetWriter,
    Demonstration,
    SceneData,
)
from shared.dataset import format as fmt
from shared.dataset.writer import encode_scene
from shared.geometry import CameraIntrinsics, Pose, spherical_camera_pose
from shared.geometry.transforms import random_quaternion


def synthetic_scene(index: int, rng: np.random.Generator, views: int = 3) -> SceneData:
    intr = CameraIntrinsics.d415(32, 24)
    scene_views = [
        CameraView(
            intr,
            spherical_camera_pose(0.8, rng.uniform(30, 60), rng.uniform(-150, 150)),
            rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
            np.round(rng.uniform(0.3, 1.3, (24, 32)) / fmt.DEPTH_SCALE).astype(np.float32)
            * np.float32(fmt.DEPTH_SCALE),
            rng.integers(0, 6, (24, 32), dtype=np.uint8),
        )
        for _ in range(views)
    ]
    demos = [
        Demonstration(k, Pose(rng.normal(size=3), random_quaternion(rng)), rng.normal(size=(7 + k, 7)))
        for k in range(2)
    ]
    record = {
        "scenario": "prism-simple",
        "scene_index": index,
        "objects": [{"index": 0}, {"index": 1}],
        "light": {"direction": [0, 0, 1]},
        "views": [{} for _ in range(views)],
        "demos": [{"object": d.object_index, "samples": len(d.trajectory)} for d in demos],
    }
    return SceneData(index, record, scene_views, demos)


def write(path, scenes):
    with DatasetWriter(path, {"scenario": "prism-simple", "preset": "tiny"}) as w:
        for s in scenes:
            w.write(encode_scene(s), s.record)


@pytest.fixture()
def scenes():
    rng = np.random.default_rng(0)
    return [synthetic_scene(i, rng) for i in range(3)]


def test_round_trip_is_exact(tmp_path, scenes):
    path = tmp_path / "d.mcap"
    write(path, scenes)
    reader = DatasetReader(path)
    assert len(reader) == 3 and reader.info["demos"] == 6 and reader.info["objects"] == 6
    for original in reversed(scenes):  # random access, any order
        got = reader.scene(original.index)
        assert got.record == original.record
        for a, b in zip(got.views, original.views):
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.ids, b.ids)
            assert np.allclose(a.depth, b.depth, atol=1e-7)
            assert a.intrinsics == b.intrinsics
            assert np.allclose(a.world_from_camera.matrix(), b.world_from_camera.matrix(), atol=1e-12)
        for a, b in zip(got.demos, original.demos):
            assert a.object_index == b.object_index
            assert np.allclose(a.trajectory[:, :3], b.trajectory[:, :3])
            assert np.allclose(a.grasp.as_array(), b.grasp.as_array())
    assert [r["scene_index"] for r in reader.records()] == [0, 1, 2]


def test_view_subset_and_pickling(tmp_path, scenes):
    path = tmp_path / "d.mcap"
    write(path, scenes)
    reader = DatasetReader(path)
    sub = reader.scene(1, views=[2])
    assert len(sub.views) == 1 and np.array_equal(sub.views[0].rgb, scenes[1].views[2].rgb)
    clone = pickle.loads(pickle.dumps(reader))  # what a DataLoader worker receives
    assert np.array_equal(clone.scene(2).views[0].rgb, scenes[2].views[0].rgb)
    with pytest.raises(IndexError):
        reader.scene(3)


def test_plain_mcap_reader_sees_foxglove_schemas(tmp_path, scenes):
    path = tmp_path / "d.mcap"
    write(path, scenes)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert by_topic[fmt.TOPIC_RGB].name == "foxglove.CompressedImage"
        assert by_topic[fmt.TOPIC_DEPTH].name == "foxglove.CompressedImage"
        assert by_topic[fmt.TOPIC_CALIBRATION].name == "foxglove.CameraCalibration"
        assert by_topic[fmt.TOPIC_TF].name == "foxglove.FrameTransform"
        assert by_topic[fmt.TOPIC_TRAJECTORY].name == "foxglove.PosesInFrame"
        assert by_topic[fmt.TOPIC_GRASP].name == "foxglove.PoseInFrame"
        assert by_topic[fmt.TOPIC_SCENE].encoding == "jsonschema"
        times = [m.log_time for _, c, m in reader.iter_messages(topics=[fmt.TOPIC_SCENE])]
        assert times == [fmt.scene_start(i) for i in range(3)]
        first = next(m for _, c, m in reader.iter_messages(topics=[fmt.TOPIC_SCENE]))
        assert json.loads(first.data)["scene_index"] == 0


def test_failed_write_leaves_no_file(tmp_path, scenes):
    path = tmp_path / "d.mcap"
    with pytest.raises(RuntimeError), DatasetWriter(path, {}) as w:
        w.write(encode_scene(scenes[0]), scenes[0].record)
        raise RuntimeError("crash mid-way")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", None])
def test_bad_files_are_user_errors(tmp_path, scenes, content):
    path = tmp_path / "bad.mcap"
    if content is None:  # a real MCAP cut in half
        write(tmp_path / "good.mcap", scenes)
        data = (tmp_path / "good.mcap").read_bytes()
        content = data[: len(data) // 2]
    path.write_bytes(content)
    with pytest.raises(UserError):
        DatasetReader(path)
    with pytest.raises(UserError):
        DatasetReader(tmp_path / "missing.mcap")


def tampered(tmp_path, scenes, scene: int, change) -> DatasetReader:
    """The scenes written with `change(messages, record)` applied to scene number `scene`."""
    path = tmp_path / "tampered.mcap"
    with DatasetWriter(path, {}) as w:
        for s in scenes:
            messages, record = encode_scene(s), json.loads(json.dumps(s.record))
            if s.index == scene:
                messages, record = change(messages, record)
            w.write(messages, record)
    return DatasetReader(path)


def replace_first(topic, data):
    def change(messages, record):
        k = next(i for i, m in enumerate(messages) if m.topic == topic)
        messages[k] = type(messages[k])(topic, messages[k].log_time, data)
        return messages, record

    return change


@pytest.mark.parametrize(
    "change, words",
    [
        (replace_first(fmt.TOPIC_GRASP, b"\xff\xff\xff\xff garbage"), "DecodeError"),
        (replace_first(fmt.TOPIC_RGB, b""), "image"),
        (replace_first(fmt.TOPIC_SCENE, b'{"demos": []}'), "IndexError"),  # demonstrations the record does not list
        (lambda m, r: ([x for x in m if x.topic != fmt.TOPIC_DEPTH], r), "KeyError"),
    ],
)
def test_a_corrupt_message_inside_a_scene_names_the_file_and_scene(tmp_path, scenes, change, words):
    reader = tampered(tmp_path, scenes, 1, change)
    reader.scene(0)  # the other scenes still read
    with pytest.raises(UserError) as err:
        reader.scene(1)
    assert str(err.value).startswith(f"{reader.path}: scene 1 is corrupt") and words in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("where", ["records", "crc"])
def test_a_flipped_byte_in_a_chunk_is_caught_by_its_crc(tmp_path, where):
    """One byte of the last scene's chunk flipped on disk: in its compressed records, or in the CRC it
    stores (then the data decompresses fine and only CRC validation notices): reading that scene
    fails, naming it; scene 0's chunk still reads."""
    rng = np.random.default_rng(1)
    scenes = [synthetic_scene(i, rng) for i in range(10)]  # several chunks (64 KiB each, at least)
    path = tmp_path / "d.mcap"
    write(path, scenes)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    last = len(scenes) - 1
    chunk = next(c for c in chunks if c.message_start_time <= fmt.scene_start(last) <= c.message_end_time)
    assert chunk.message_start_time > fmt.scene_start(0)  # scene 0 lives in another chunk
    # a Chunk record: opcode (1), length (8), start and end time (8 + 8), uncompressed size (8), CRC (4), ...
    offset = chunk.chunk_start_offset + (33 if where == "crc" else chunk.chunk_length - 20)
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))
    reader = DatasetReader(path)
    reader.scene(0)
    with pytest.raises(UserError, match=rf"{path.name}: scene {last} is corrupt"):
        reader.scene(last)
