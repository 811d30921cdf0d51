"""The values an episode passes around: the planner's answer and protocol, and each attempt's
record and the episode's result (no simulator here, so planners, recorders and reports can
use them without PyBullet)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from shared.dataset.scene import CameraView
from shared.evaluation.scoring import Attempt, EpisodeScore
from shared.geometry import Pose


@dataclass(frozen=True)
class PlannedGrasp:
    """A planner's answer: the TCP pose to execute and, optionally, its ranked candidates.

    `candidates` (K, 7) as x, y, z, qx, qy, qz, qw, best first, and their `values` (K,) are only
    recorded (`--record`); the pose executed is `pose`."""

    pose: Pose
    candidates: np.ndarray | None = None
    values: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.pose, Pose):
            raise TypeError(f"PlannedGrasp.pose must be a Pose, got {type(self.pose).__name__}")
        if not (np.all(np.isfinite(self.pose.position)) and np.all(np.isfinite(self.pose.quaternion))):
            raise ValueError("the planned grasp pose is not finite")
        if self.candidates is not None:
            c = np.asarray(self.candidates, dtype=np.float64).reshape(-1, 7)
            object.__setattr__(self, "candidates", c)
            if self.values is not None:
                v = np.asarray(self.values, dtype=np.float64).reshape(-1)
                if v.shape[0] != c.shape[0]:
                    raise ValueError(f"{c.shape[0]} candidates but {v.shape[0]} values")
                object.__setattr__(self, "values", v)
        elif self.values is not None:
            raise ValueError("values given without candidates")


Planner = Callable[[list[CameraView]], PlannedGrasp]
"""planner(views) -> the grasp to execute, from the current source views."""


@runtime_checkable
class ScenePlanner(Protocol):
    """A planner that reads ground truth (a baseline): the episode shows it the live scene
    (`shared.evaluation.episode.EpisodeScene`) before each attempt. Model planners never are."""

    def see(self, scene: Any) -> None: ...

    def __call__(self, views: list[CameraView]) -> PlannedGrasp: ...


PlannerFactory = Callable[[int], Planner]
"""planner_factory(seed) -> a planner whose randomness is seeded by `seed` (one per episode)."""


@dataclass(frozen=True)
class AttemptRecord:
    attempt: Attempt
    stage: str  # GraspOutcome.stage: "lifted", "pregrasp-collision", "approach-contact", ...
    pose: Pose  # the TCP pose executed
    planner_seconds: float
    simulation_seconds: float  # execute_grasp, removal and settling
    tcp_distance_m: float = float("nan")  # executed TCP to the nearest object's surface, before the grasp


@dataclass(frozen=True)
class EpisodeTimings:
    build_seconds: float  # scene construction (0 when the caller built it)
    render_seconds: float
    planner_seconds: float
    simulation_seconds: float


@dataclass(frozen=True)
class EpisodeResult:
    scenario: str
    scene_index: int
    objects: int  # n at the start
    attempts: tuple[AttemptRecord, ...]
    score: EpisodeScore
    timings: EpisodeTimings
    labels: dict[int, str] = field(default_factory=dict)  # objects at the start: index -> what it is

    @property
    def outcomes(self) -> list[Attempt]:
        return [a.attempt for a in self.attempts]

    @property
    def stages(self) -> list[str]:
        return [a.stage for a in self.attempts]

    def summary(self) -> dict[str, Any]:
        """A JSON-ready summary (recorded in the episode's MCAP metadata)."""
        s = self.score
        return {
            "scenario": self.scenario,
            "scene_index": self.scene_index,
            "objects": self.objects,
            "attempts": s.attempts,
            "lifted_strict": s.lifted_strict,
            "lifted_with_recovery": s.lifted_with_recovery,
            "cleared_vgn": s.cleared_vgn,
            "attempts_vgn": s.attempts_vgn,
            "stages": self.stages,
            "timings": {
                "build_seconds": self.timings.build_seconds,
                "render_seconds": self.timings.render_seconds,
                "planner_seconds": self.timings.planner_seconds,
                "simulation_seconds": self.timings.simulation_seconds,
            },
        }
