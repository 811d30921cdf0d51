"""Recording a grasping episode to an MCAP file, to look at its attempts in Foxglove.

One file per episode. Attempt k owns the log-time range [k s, (k + 1) s):

- at k s + (v + 1) ms the observation the planner saw, in the dataset's encoding
  (`shared.dataset.writer.encode_scene`): /scene (JSON record: the objects still there, at their
  current poses, plus "attempt": k), /camera/tf, /camera/calibration, /camera/rgb, /camera/depth,
  /camera/ids for the three source views;
- at k s + 500 ms /eval/candidates (foxglove.PosesInFrame: the planner's top candidates, best
  first, in the world frame), /eval/grasp (foxglove.PoseInFrame: the pose executed) and
  /eval/outcome (JSON `fedgrasp.GraspAttempt`: lifted, object, stage, pose, the candidates'
  values, timings).

After the last attempt one more observation (index = number of attempts) shows the final
state. A metadata record `fedgrasp.episode` holds the episode's configuration and score. The
file is written under a temporary name and renamed when complete; an episode that fails leaves
nothing behind.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.writer import CompressionType, Writer

from shared.base.files import close_atomically, open_atomically
from shared.dataset import codec
from shared.dataset import format as fmt
from shared.dataset.scene import CameraView, SceneData
from shared.dataset.writer import PROTO_TOPICS, encode_scene, register_protobuf_channels

if TYPE_CHECKING:
    from shared.evaluation.episode_types import AttemptRecord, PlannedGrasp

TOPIC_CANDIDATES = "/eval/candidates"
TOPIC_GRASP = "/eval/grasp"
TOPIC_OUTCOME = "/eval/outcome"
OBSERVATION_TOPICS = (
    fmt.TOPIC_SCENE,
    fmt.TOPIC_TF,
    fmt.TOPIC_CALIBRATION,
    fmt.TOPIC_RGB,
    fmt.TOPIC_DEPTH,
    fmt.TOPIC_IDS,
)
ATTEMPT_OFFSET_NS = 500_000_000
METADATA_NAME = "fedgrasp.episode"
OUTCOME_SCHEMA_NAME = "fedgrasp.GraspAttempt"
OUTCOME_JSON_SCHEMA = {
    "title": OUTCOME_SCHEMA_NAME,
    "type": "object",
    "required": ["attempt", "lifted", "object_index", "stage", "pose"],
    "properties": {
        "attempt": {"type": "integer"},
        "lifted": {"type": "boolean"},
        "object_index": {"type": ["integer", "null"]},
        "stage": {"type": "string"},
        "pose": {"type": "array", "items": {"type": "number"}},
        "values": {"type": ["array", "null"], "items": {"type": "number"}},
        "planner_seconds": {"type": "number"},
        "simulation_seconds": {"type": "number"},
    },
}


def attempt_time(attempt: int) -> int:
    return fmt.scene_start(attempt) + ATTEMPT_OFFSET_NS


class EpisodeRecorder:
    """Context manager: `with EpisodeRecorder(path) as rec: run_episode(cfg, planner, rec)`.

    `top` candidates per attempt are kept; `info` goes into the file's metadata beside what the
    episode reports (`start`, `summary`)."""

    def __init__(self, path: str | Path, top: int = 32, info: dict[str, Any] | None = None):
        if top < 1:
            raise ValueError(f"top must be >= 1, got {top}")
        self.path = Path(path)
        self.top = top
        self.info: dict[str, Any] = dict(info or {})
        self.result: dict[str, Any] = {}
        self._tmp: Path | None = None
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self.observations = 0
        self.attempts = 0

    # --- file lifecycle ---------------------------------------------------------------------
    def __enter__(self) -> EpisodeRecorder:
        self._file, self._tmp = open_atomically(self.path)
        self._writer = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="fedgrasp")
        self._register()
        return self

    def _register(self) -> None:
        w = self._writer
        assert w is not None  # started by __enter__
        scene_schema = w.register_schema(
            fmt.SCENE_SCHEMA_NAME, "jsonschema", json.dumps(fmt.SCENE_JSON_SCHEMA).encode()
        )
        outcome_schema = w.register_schema(OUTCOME_SCHEMA_NAME, "jsonschema", json.dumps(OUTCOME_JSON_SCHEMA).encode())
        self._channels[fmt.TOPIC_SCENE] = w.register_channel(fmt.TOPIC_SCENE, "json", scene_schema)
        self._channels[TOPIC_OUTCOME] = w.register_channel(TOPIC_OUTCOME, "json", outcome_schema)
        proto = {t: PROTO_TOPICS[t] for t in OBSERVATION_TOPICS[1:]}
        proto[TOPIC_CANDIDATES] = codec.PosesInFrame
        proto[TOPIC_GRASP] = codec.PoseInFrame
        self._channels.update(register_protobuf_channels(w, proto))

    def __exit__(self, exc_type, exc, tb) -> None:
        close_atomically(self._file, self._tmp, self.path, self._finish if exc_type is None else None)

    def _finish(self) -> None:
        assert self._writer is not None  # started by __enter__
        meta = {**self.info, **self.result, "observations": self.observations, "attempts_recorded": self.attempts}
        self._writer.add_metadata(METADATA_NAME, {k: json.dumps(v) for k, v in meta.items()})
        self._writer.finish()

    def _add(self, topic: str, ns: int, data: bytes) -> None:
        if self._writer is None:
            raise RuntimeError("EpisodeRecorder is used outside its `with` block")
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns)

    # --- what the episode reports -----------------------------------------------------------
    def start(self, info: dict[str, Any]) -> None:
        self.info.update(info)

    def observation(self, attempt: int, record: dict[str, Any], views: list[CameraView]) -> None:
        for m in encode_scene(SceneData(attempt, record, list(views)), position=attempt):
            self._add(m.topic, m.log_time, m.data)
        self.observations += 1

    def attempt(self, attempt: int, planned: PlannedGrasp, record: AttemptRecord) -> None:
        t = attempt_time(attempt)
        if planned.candidates is not None and len(planned.candidates):
            candidates = planned.candidates[: self.top]
        else:
            candidates = planned.pose.as_array()[None]
        values = None if planned.values is None else [float(v) for v in planned.values[: self.top]]
        self._add(TOPIC_CANDIDATES, t, codec.trajectory_message(t, candidates).SerializeToString())
        self._add(TOPIC_GRASP, t, codec.grasp_message(t, record.pose).SerializeToString())
        outcome = {
            "attempt": attempt,
            "lifted": record.attempt.lifted,
            "object_index": record.attempt.object_index,
            "stage": record.stage,
            "pose": record.pose.as_array().tolist(),
            "values": values,
            "planner_seconds": record.planner_seconds,
            "simulation_seconds": record.simulation_seconds,
        }
        self._add(TOPIC_OUTCOME, t, json.dumps(outcome).encode())
        self.attempts += 1

    def summary(self, result: dict[str, Any]) -> None:
        self.result = dict(result)
