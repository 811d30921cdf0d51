"""Per-object outcomes of grasp evaluations: what each attempt did to which object, kept on disk.

An evaluation's aggregates (`shared.evaluation.scoring`) are computed from these records, and the
records are kept beside its JSON (`save_evaluation`), so two models evaluated on the same scenes
and planner seeds can be compared object by object afterwards (`shared.evaluation.paired`).

One `EpisodeOutcome` per (scenario, scene, repeat): the scene's seed and seed stream, the repeat's
planner seed, each object at the start (its scene-record index and what it is: "red L-shape" or a
YCB name) with the attempt that lifted it, and each attempt (its number, whether and what it lifted,
the simulator's stage, and the executed TCP's distance to the nearest object's surface before the
grasp moved anything). An object is a *strict* success when it was lifted within the first n
attempts of its n-object scene, and lifted *with recovery* within the first 2n (thesis 3.3.3).
"""

from __future__ import annotations

import gzip
import io
import json
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_path, atomic_write_json
from shared.evaluation.scoring import Attempt, EpisodeScore, score_episode

Key = tuple[str, int, int]  # (scenario, scene index, repeat)


def object_label(record: dict[str, Any]) -> str:
    """What an object is, from its scene record: "<colour> <shape>" for prisms, the YCB name otherwise."""
    prism = record.get("prism")
    if prism:
        return f"{prism['colour']} {prism['shape']}"
    return str(record.get("name", "?"))


@dataclass(frozen=True)
class AttemptOutcome:
    number: int  # 0-based, in the order executed
    lifted: bool
    object_index: int | None  # the lifted object's scene-record index (None: nothing lifted)
    stage: str  # the simulator's outcome stage: "lifted", "pregrasp-collision", ...
    tcp_distance_m: float  # executed TCP to the nearest present object's surface, before the grasp (0: touching)


@dataclass(frozen=True)
class ObjectOutcome:
    index: int  # scene-record index
    label: str  # object_label of its record
    lifted_at: int | None  # the attempt number that lifted it (None: never)

    def strict(self, objects: int) -> bool:
        return self.lifted_at is not None and self.lifted_at < objects

    def with_recovery(self, objects: int) -> bool:
        return self.lifted_at is not None and self.lifted_at < 2 * objects


@dataclass(frozen=True)
class EpisodeOutcome:
    scenario: str
    scene_index: int
    scene_seed: int
    seed_stream: str
    repeat: int
    planner_seed: int
    objects: tuple[ObjectOutcome, ...]
    attempts: tuple[AttemptOutcome, ...]

    @property
    def key(self) -> Key:
        return (self.scenario, self.scene_index, self.repeat)

    def score(self) -> EpisodeScore:
        """The episode's counts (the one path from outcomes to rates)."""
        return score_episode([Attempt(a.lifted, a.object_index) for a in self.attempts], len(self.objects))

    def to_record(self) -> dict[str, Any]:
        n = len(self.objects)
        return {
            "scenario": self.scenario,
            "scene": self.scene_index,
            "scene_seed": self.scene_seed,
            "seed_stream": self.seed_stream,
            "repeat": self.repeat,
            "planner_seed": self.planner_seed,
            "objects": [
                {**asdict(o), "strict": o.strict(n), "with_recovery": o.with_recovery(n)} for o in self.objects
            ],
            "attempts": [asdict(a) for a in self.attempts],
        }

    @classmethod
    def from_record(cls, r: dict[str, Any]) -> EpisodeOutcome:
        """The outcome a `to_record` dict describes; KeyError/TypeError/ValueError when it is not one."""
        objects = tuple(
            ObjectOutcome(int(o["index"]), str(o["label"]), None if o["lifted_at"] is None else int(o["lifted_at"]))
            for o in r["objects"]
        )
        attempts = tuple(
            AttemptOutcome(
                int(a["number"]),
                bool(a["lifted"]),
                None if a["object_index"] is None else int(a["object_index"]),
                str(a["stage"]),
                float(a["tcp_distance_m"]),
            )
            for a in r["attempts"]
        )
        out = cls(
            str(r["scenario"]),
            int(r["scene"]),
            int(r["scene_seed"]),
            str(r["seed_stream"]),
            int(r["repeat"]),
            int(r["planner_seed"]),
            objects,
            attempts,
        )
        out.score()  # raises ValueError on an impossible sequence
        again = episode_outcome(*astuple_head(out), {o.index: o.label for o in objects}, attempts)
        if again.objects != objects:
            raise ValueError("the objects' lifted_at disagree with the attempts")
        return out


def astuple_head(e: EpisodeOutcome) -> tuple[str, int, int, str, int, int]:
    return (e.scenario, e.scene_index, e.scene_seed, e.seed_stream, e.repeat, e.planner_seed)


def episode_outcome(
    scenario: str,
    scene_index: int,
    scene_seed: int,
    seed_stream: str,
    repeat: int,
    planner_seed: int,
    labels: dict[int, str],
    attempts: Iterable[AttemptOutcome],
) -> EpisodeOutcome:
    """An episode's outcome from its objects at the start (`labels`: index -> label) and its attempts."""
    attempts = tuple(attempts)
    lifted_at: dict[int, int] = {}
    for a in attempts:
        if a.lifted and a.object_index is not None:
            lifted_at.setdefault(a.object_index, a.number)
    objects = tuple(ObjectOutcome(i, labels[i], lifted_at.get(i)) for i in sorted(labels))
    return EpisodeOutcome(scenario, scene_index, scene_seed, seed_stream, repeat, planner_seed, objects, attempts)


# --- on disk ------------------------------------------------------------------------------------


def outcomes_path(result_json: Path) -> Path:
    """Where an evaluation's outcomes live: `NAME.episodes.jsonl.gz` beside `NAME.json`."""
    result_json = Path(result_json)
    stem = result_json.name[: -len(".json")] if result_json.name.endswith(".json") else result_json.name
    return result_json.with_name(stem + ".episodes.jsonl.gz")


def write_outcomes(path: Path, records: Iterable[dict[str, Any]]) -> None:
    """gzip-compressed JSON lines, written atomically; mtime 0 so equal outcomes give equal bytes."""
    with (
        atomic_path(Path(path)) as tmp,
        open(tmp, "wb") as raw,
        gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as gz,
    ):
        for r in records:
            gz.write((json.dumps(r, sort_keys=True) + "\n").encode())


def read_outcomes(path: Path) -> Iterator[dict[str, Any]]:
    """The records of an outcomes file; a UserError naming it when it is missing or not one."""
    path = Path(path)
    try:
        with gzip.open(path, "rt") as f:
            text = f.read()
    except FileNotFoundError:
        raise UserError(f"{path}: no such outcomes file") from None
    except (OSError, EOFError, UnicodeDecodeError, gzip.BadGzipFile) as e:
        raise UserError(f"{path}: not a gzip-compressed JSON-lines file ({e})") from None
    for n, line in enumerate(io.StringIO(text), 1):
        if line.strip():
            try:
                yield json.loads(line)
            except json.JSONDecodeError as e:
                raise UserError(f"{path}:{n}: not JSON ({e.msg})") from None


def save_evaluation(out: Path, result: dict[str, Any]) -> Path:
    """Write an evaluation's JSON without its "episodes" and the episodes beside it (outcomes_path);
    the JSON names the file (relative to itself). Returns the outcomes file."""
    result = dict(result)
    episodes = result.pop("episodes")
    path = outcomes_path(out)
    write_outcomes(path, episodes)
    result["episodes_file"] = path.name
    atomic_write_json(out, result)
    return path


def load_episodes(result_json: Path) -> list[EpisodeOutcome]:
    """The episode outcomes of an evaluation saved with `save_evaluation`."""
    result_json = Path(result_json)
    try:
        name = json.loads(result_json.read_text()).get("episodes_file")
    except (OSError, json.JSONDecodeError, AttributeError) as e:
        raise UserError(f"{result_json}: not an evaluation's JSON ({e})") from None
    if not name:
        raise UserError(f"{result_json} keeps no per-object outcomes (made before they were kept); evaluate again")
    path = result_json.with_name(name)
    try:
        return [EpisodeOutcome.from_record(r) for r in read_outcomes(path)]
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{path}: not an episode outcome ({e})") from None


def events_folder(out: Path) -> Path:
    """Where an evaluation's TensorBoard events go: a folder named after its JSON (`X.json`: `X.events/`)."""
    return out.with_name(out.stem + ".events")


class RunningRates:
    """An evaluation as it goes, in TensorBoard: per scenario, at its k-th episode, the strict and
    with-recovery success over the objects seen so far (the same pooled rate the JSON ends with,
    for one repeat). Every episode counts once: the folder's earlier events are purged."""

    def __init__(self, out: Path) -> None:
        from shared.engine.events import EventLog

        self.events = EventLog(events_folder(out))
        self.seen: dict[str, list[int]] = {}  # scenario -> [episodes, objects, strict, with recovery]

    def __call__(self, outcome: EpisodeOutcome) -> None:
        n = len(outcome.objects)
        counts = self.seen.setdefault(outcome.scenario, [0, 0, 0, 0])
        counts[0] += 1
        counts[1] += n
        counts[2] += sum(o.strict(n) for o in outcome.objects)
        counts[3] += sum(o.with_recovery(n) for o in outcome.objects)
        rates = {"strict_success": counts[2] / max(1, counts[1]), "lifted_with_recovery": counts[3] / max(1, counts[1])}
        self.events.scalars(counts[0], rates, prefix=f"eval/{outcome.scenario}/")
        self.events.flush()

    def close(self) -> None:
        self.events.close()
