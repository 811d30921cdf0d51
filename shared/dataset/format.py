"""The on-disk layout of a fedgrasp dataset (one MCAP file).

- Every scene i owns the log-time range [i s, (i + 1) s): the scene record at i s, view v at
  i s + (v + 1) ms, demonstration d at i s + 900 ms + d us. Reading scene i is one indexed range.
- Topics and schemas (Foxglove protobuf, so files open in Foxglove / Lichtblick):
  /scene (JSON, `fedgrasp.SceneRecord`), /camera/tf (foxglove.FrameTransform world -> camera_v),
  /camera/calibration (foxglove.CameraCalibration), /camera/rgb (foxglove.CompressedImage, PNG),
  /camera/depth (foxglove.CompressedImage, 16-bit PNG, DEPTH_SCALE metres per unit, 0 = none),
  /camera/ids (foxglove.CompressedImage, 8-bit PNG object ids), /demo/grasp (foxglove.PoseInFrame),
  /demo/trajectory (foxglove.PosesInFrame). Demonstrations appear in the order of the scene
  record's "demos" list, which names each one's object.
- A metadata record `fedgrasp.dataset` holds the file's summary (see `DatasetInfo`).
"""

from __future__ import annotations

NS_PER_SCENE = 1_000_000_000
NS_PER_VIEW = 1_000_000
DEMO_OFFSET_NS = 900_000_000
NS_PER_DEMO = 1_000
MAX_VIEWS = 899
FORMAT_VERSION = 1
DEPTH_SCALE = 1e-4  # metres per unit of the 16-bit depth PNG: 0.1 mm steps up to 6.55 m
METADATA_NAME = "fedgrasp.dataset"
WORLD_FRAME = "world"

TOPIC_SCENE = "/scene"
TOPIC_TF = "/camera/tf"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_RGB = "/camera/rgb"
TOPIC_DEPTH = "/camera/depth"
TOPIC_IDS = "/camera/ids"
TOPIC_GRASP = "/demo/grasp"
TOPIC_TRAJECTORY = "/demo/trajectory"

SCENE_SCHEMA_NAME = "fedgrasp.SceneRecord"
SCENE_JSON_SCHEMA = {
    "title": SCENE_SCHEMA_NAME,
    "type": "object",
    "required": ["scenario", "scene_index", "objects", "light", "views", "demos"],
    "properties": {
        "scenario": {"type": "string"},
        "scene_index": {"type": "integer"},
        "seed": {"type": "integer"},
        "objects": {"type": "array", "items": {"type": "object"}},
        "light": {"type": "object"},
        "views": {"type": "array", "items": {"type": "object"}},
        "demos": {"type": "array", "items": {"type": "object"}},
    },
}


def scene_start(index: int) -> int:
    return index * NS_PER_SCENE


def view_time(index: int, view: int) -> int:
    return scene_start(index) + (view + 1) * NS_PER_VIEW


def demo_time(index: int, demo: int) -> int:
    return scene_start(index) + DEMO_OFFSET_NS + demo * NS_PER_DEMO


def camera_frame(view: int) -> str:
    return f"camera_{view}"
