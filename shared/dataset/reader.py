"""Random access to the scenes of a fedgrasp MCAP dataset.

`DatasetReader` opens the file lazily and drops the handle when pickled, so a PyTorch
`Dataset` can hold one and be used from DataLoader worker processes.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from zstandard import ZstdError

from shared.base.errors import UserError
from shared.dataset import codec
from shared.dataset import format as fmt
from shared.dataset.scene import CameraView, Demonstration, SceneData
from shared.dataset.writer import PROTO_TOPICS


class DatasetReader:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"dataset not found: {self.path}")
        self._file = None
        self._reader = None
        self.info = self._read_info()

    def _open(self):
        if self._reader is None:
            self._file = open(self.path, "rb")
            self._reader = make_reader(self._file, validate_crcs=True)  # a flipped byte is an error, not data
        return self._reader

    def _read_info(self) -> dict[str, Any]:
        try:
            reader = self._open()
            summary = reader.get_summary()
            meta = [m for m in reader.iter_metadata() if m.name == fmt.METADATA_NAME]
        except (McapError, ZstdError, ValueError, EOFError, OSError, KeyError) as e:
            raise UserError(
                f"{self.path} is not a readable MCAP file ({type(e).__name__}: {e})".splitlines()[0]
            ) from None
        if summary is None or not meta:
            raise UserError(f"{self.path} is not a fedgrasp dataset (no {fmt.METADATA_NAME} metadata)")
        info = {k: json.loads(v) for k, v in meta[0].metadata.items()}
        info["schemas"] = sorted({s.name for s in summary.schemas.values()})
        info["message_counts"] = {
            summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
        }
        return info

    def __len__(self) -> int:
        return int(self.info["scenes"])

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_file"] = state["_reader"] = None
        return state

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file = self._reader = None

    def records(self):
        """The JSON scene records of all scenes, in order (no images decoded)."""
        for _, _, msg in self._open().iter_messages(topics=[fmt.TOPIC_SCENE]):
            yield json.loads(msg.data)

    def scene(self, index: int, views: list[int] | None = None) -> SceneData:
        """The file's scene number `index` (0-based) with all its views (or only `views`),
        cameras and demonstrations. Its scenario-wide number is `record["scene_index"]`."""
        if not 0 <= index < len(self):
            raise IndexError(f"scene {index} out of range (dataset has {len(self)})")
        start = fmt.scene_start(index)
        try:
            return self._scene(index, start, views)
        except (McapError, ZstdError, ValueError, EOFError, DecodeError, KeyError, IndexError, TypeError) as e:
            what = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            raise UserError(f"{self.path}: scene {index} is corrupt ({what})".splitlines()[0]) from None

    def _scene(self, index: int, start: int, views: list[int] | None) -> SceneData:
        by_time: dict[int, dict[str, Any]] = defaultdict(dict)
        record = None
        for _, channel, msg in self._open().iter_messages(starting_at=start, ending_before=start + fmt.NS_PER_SCENE):
            if channel.topic == fmt.TOPIC_SCENE:
                record = json.loads(msg.data)
                continue
            if views is not None and msg.log_time < start + fmt.DEMO_OFFSET_NS:
                if (msg.log_time - start) // fmt.NS_PER_VIEW - 1 not in views:
                    continue
            parsed = PROTO_TOPICS[channel.topic]()
            parsed.ParseFromString(msg.data)
            by_time[msg.log_time][channel.topic] = parsed
        if record is None:
            raise UserError(f"{self.path}: scene {index} has no scene record")
        scene = SceneData(index=index, record=record)
        for t in sorted(by_time):
            msgs = by_time[t]
            if fmt.TOPIC_RGB in msgs:
                scene.views.append(_view(msgs))
            elif fmt.TOPIC_GRASP in msgs:
                k = len(scene.demos)
                scene.demos.append(
                    Demonstration(
                        object_index=int(record["demos"][k]["object"]),
                        grasp=codec.pose_from_message(msgs[fmt.TOPIC_GRASP]),
                        trajectory=codec.trajectory_from_message(msgs[fmt.TOPIC_TRAJECTORY]),
                    )
                )
        return scene


def _view(msgs: dict[str, Any]) -> CameraView:
    return CameraView(
        intrinsics=codec.intrinsics_from_calibration(msgs[fmt.TOPIC_CALIBRATION]),
        world_from_camera=codec.pose_from_transform(msgs[fmt.TOPIC_TF]),
        rgb=codec.decode_image(msgs[fmt.TOPIC_RGB].data),
        depth=codec.units_to_depth(codec.decode_image(msgs[fmt.TOPIC_DEPTH].data)),
        ids=codec.decode_image(msgs[fmt.TOPIC_IDS].data),
    )


def fingerprint(path: str | Path) -> dict[str, Any]:
    """A cheap content fingerprint of a dataset file: name, size and a hash of its head and tail."""
    import hashlib

    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
        f.seek(max(0, size - (1 << 20)))
        h.update(f.read(1 << 20))
    return {"name": path.name, "size": size, "sha256_head_tail": h.hexdigest()[:16]}


def scene_hashes(path: str | Path) -> list[str]:
    """A content hash of every scene of a dataset file, in order: SHA-256 over its messages' topics,
    log times and payloads (images as encoded, the scene record as written). Equal hashes mean equal
    scenes whatever the file's other bytes (chunking, compression, metadata); a re-rendered file is
    checked scene by scene against the hashes of the one it replaces."""
    import hashlib

    reader = DatasetReader(path)
    try:
        hashes = [hashlib.sha256() for _ in range(len(reader))]
        for _, channel, msg in reader._open().iter_messages(log_time_order=True):
            index = msg.log_time // fmt.NS_PER_SCENE
            if not 0 <= index < len(hashes):
                raise UserError(f"{path}: a message at log time {msg.log_time} lies outside its {len(hashes)} scenes")
            h = hashes[index]
            h.update(channel.topic.encode())
            h.update(int(msg.log_time).to_bytes(8, "little"))
            h.update(len(msg.data).to_bytes(8, "little"))
            h.update(msg.data)
        return [h.hexdigest()[:20] for h in hashes]
    finally:
        reader.close()
