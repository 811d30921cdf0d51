"""Writes scenes to a fedgrasp MCAP dataset, atomically (temporary name, then rename)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from shared.base.files import close_atomically, open_atomically
from shared.dataset import codec
from shared.dataset import format as fmt
from shared.dataset.scene import SceneData

if TYPE_CHECKING:
    from google.protobuf.message import Message

PROTO_TOPICS = {
    fmt.TOPIC_TF: codec.FrameTransform,
    fmt.TOPIC_CALIBRATION: codec.CameraCalibration,
    fmt.TOPIC_RGB: codec.CompressedImage,
    fmt.TOPIC_DEPTH: codec.CompressedImage,
    fmt.TOPIC_IDS: codec.CompressedImage,
    fmt.TOPIC_GRASP: codec.PoseInFrame,
    fmt.TOPIC_TRAJECTORY: codec.PosesInFrame,
}


@dataclass(frozen=True)
class EncodedMessage:
    topic: str
    log_time: int
    data: bytes


def encode_scene(scene: SceneData, position: int | None = None) -> list[EncodedMessage]:
    """Serialise one scene (PNG-encodes its images); cheap to send between processes.

    `position` is the scene's place in the file (default: its index), which sets its log times;
    a shard that starts at scene K stores scene K + i at position i.
    """
    if len(scene.views) > fmt.MAX_VIEWS:
        raise ValueError(f"at most {fmt.MAX_VIEWS} views per scene")
    i = scene.index if position is None else position
    out = [EncodedMessage(fmt.TOPIC_SCENE, fmt.scene_start(i), json.dumps(scene.record, sort_keys=True).encode())]
    for v, view in enumerate(scene.views):
        t, frame = fmt.view_time(i, v), fmt.camera_frame(v)
        msgs: dict[str, Message] = {
            fmt.TOPIC_TF: codec.transform_message(t, frame, view.world_from_camera),
            fmt.TOPIC_CALIBRATION: codec.calibration_message(t, frame, view.intrinsics),
            fmt.TOPIC_RGB: codec.image_message(t, frame, codec.encode_png(view.rgb)),
            fmt.TOPIC_DEPTH: codec.image_message(t, frame, codec.encode_png(codec.depth_to_units(view.depth))),
            fmt.TOPIC_IDS: codec.image_message(t, frame, codec.encode_png(view.ids)),
        }
        out.extend(EncodedMessage(topic, t, m.SerializeToString()) for topic, m in msgs.items())
    for d, demo in enumerate(scene.demos):
        t = fmt.demo_time(i, d)
        out.append(EncodedMessage(fmt.TOPIC_GRASP, t, codec.grasp_message(t, demo.grasp).SerializeToString()))
        out.append(
            EncodedMessage(fmt.TOPIC_TRAJECTORY, t, codec.trajectory_message(t, demo.trajectory).SerializeToString())
        )
    return out


class DatasetWriter:
    """Context manager: `with DatasetWriter(path, info) as w: w.write(encode_scene(s))`.

    The file appears at `path` only when the block ends without an exception.
    """

    def __init__(self, path: str | Path, info: dict[str, Any]):
        self.path = Path(path)
        self.info = dict(info)
        self._tmp: Path | None = None
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self.scenes = 0
        self.demos = 0
        self.objects = 0

    def __enter__(self) -> DatasetWriter:
        self._file, self._tmp = open_atomically(self.path)
        return self

    def _start(self, first_scene_bytes: int) -> Writer:
        # Chunks of about one scene, so reading a scene decompresses little else.
        assert self._file is not None  # opened by __enter__
        writer = Writer(self._file, chunk_size=max(64 * 1024, first_scene_bytes), compression=CompressionType.ZSTD)
        writer.start(profile="", library="fedgrasp")
        scene_schema = writer.register_schema(
            fmt.SCENE_SCHEMA_NAME, "jsonschema", json.dumps(fmt.SCENE_JSON_SCHEMA).encode()
        )
        self._channels[fmt.TOPIC_SCENE] = writer.register_channel(fmt.TOPIC_SCENE, "json", scene_schema)
        self._channels.update(register_protobuf_channels(writer, PROTO_TOPICS))
        return writer

    def write(self, messages: list[EncodedMessage], record: dict[str, Any]) -> None:
        if self._writer is None:
            self._writer = self._start(sum(len(m.data) for m in messages))
        for m in messages:
            self._writer.add_message(self._channels[m.topic], log_time=m.log_time, data=m.data, publish_time=m.log_time)
        self.scenes += 1
        self.demos += len(record.get("demos", []))
        self.objects += len(record.get("objects", []))

    def __exit__(self, exc_type, exc, tb) -> None:
        close_atomically(self._file, self._tmp, self.path, self._finish if exc_type is None else None)

    def _finish(self) -> None:
        if self._writer is None:
            raise ValueError("a dataset needs at least one scene")
        summary = {
            **self.info,
            "scenes": self.scenes,
            "demos": self.demos,
            "objects": self.objects,
            "format_version": fmt.FORMAT_VERSION,
            "depth_scale": fmt.DEPTH_SCALE,
        }
        self._writer.add_metadata(fmt.METADATA_NAME, {k: json.dumps(v) for k, v in summary.items()})
        self._writer.finish()


def register_protobuf_channels(writer: Writer, topics: dict[str, type[Message]]) -> dict[str, int]:
    """A protobuf channel per topic (one schema per message type); topic -> channel id."""
    schema_ids: dict[str, int] = {}
    channels = {}
    for topic, cls in topics.items():
        name = cls.DESCRIPTOR.full_name
        if name not in schema_ids:
            schema_ids[name] = writer.register_schema(
                name, "protobuf", build_file_descriptor_set(cls).SerializeToString()
            )
        channels[topic] = writer.register_channel(topic, "protobuf", schema_ids[name])
    return channels
