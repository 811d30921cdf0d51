"""Is the policy right? Planners that measure while they plan, on simulated episodes.

- `InspectingPlanner`: the policy on the model exactly as evaluated (uniform candidates); per
  attempt it keeps the best candidate's value, the median value of the top candidates, and the
  distance from the executed TCP to the nearest object (to its axis-aligned bounding box; 0
  inside it).
- `DemonstrationStartPlanner`: the same policy and model, but its candidates start at the
  scripted planner's verified grasps of every object present (`scenarios.demonstrations`; the
  first copy of each exact, the others perturbed as the training's near negatives) instead of
  uniformly. If it succeeds where the policy fails, the policy does not find the value's good
  peaks; if it fails too, the value leads away from grasps that work.

Both are `ScenePlanner`s (they read the live scene); their `log` holds one row per attempt of
their episode, and attempt k plans with seed + k, so an episode's rows depend on nothing but its
scene and seed. `policy_diagnostics` plays both on the same scenes (the evaluation stream's at a
seed of the caller's, which should not be the test scenes', seed 0), in `workers` processes if
asked: each episode's rows travel back with its outcome and are summarised in episode order, so
the result is the same for any number of workers (`tests/test_diagnostics.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from shared.config.policy import PolicyConfig
from shared.dataset.scene import CameraView
from shared.evaluation.episode_types import PlannedGrasp
from shared.evaluation.model_planner import planned_from_ranked
from shared.grasp.losses import NEAR_ROTATION, NEAR_TRANSLATION
from shared.grasp.model import GraspValueModel
from shared.grasp.planning import plan_grasps
from shared.grasp.poses import perturbed_poses
from shared.nerf.data import view_tensors


def distance_to_nearest_object(world: Any, point: np.ndarray) -> float:
    """Metres from `point` to the nearest object's axis-aligned bounding box (0 inside one)."""
    best = math.inf
    for obj in world.objects:
        lo, hi = (np.asarray(c) for c in world.p.getAABB(obj.body))
        best = min(best, float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - point, point - hi)))))
    return best


@dataclass
class InspectingPlanner:
    model: GraspValueModel
    cfg: PolicyConfig
    seed: int
    log: list[dict[str, float]] = field(default_factory=list)
    scene: Any = None

    def see(self, scene: Any) -> None:
        self.scene = scene

    def start(self, views: list[CameraView]) -> tuple[torch.Tensor, torch.Tensor] | None:
        return None  # uniform candidates: the policy as evaluated

    def __call__(self, views: list[CameraView]) -> PlannedGrasp:
        start = self.start(views)
        t = view_tensors(views)
        ranked = plan_grasps(
            self.model, t["images"], t["K"], t["camera_from_world"], self.cfg, self.seed + len(self.log), initial=start
        )
        planned = planned_from_ranked(ranked)
        assert planned.values is not None
        self.log.append(
            {
                "best_value": float(planned.values[0]),
                "top_median_value": float(np.median(planned.values)),
                "distance_to_object_m": distance_to_nearest_object(self.scene.world, planned.pose.position),
                "started_at_demonstrations": float(start is not None),
            }
        )
        return planned


@dataclass
class DemonstrationStartPlanner(InspectingPlanner):
    def start(self, views: list[CameraView]) -> tuple[torch.Tensor, torch.Tensor] | None:
        from scenarios.demonstrations import demonstrate

        world, rng = self.scene.world, np.random.default_rng(self.seed + len(self.log))
        grasps = []
        for obj in world.objects:
            demo, _ = demonstrate(world, obj, self.scene.objects[obj.index], self.scene.ycb, rng)
            if demo is not None:
                grasps.append(demo.grasp)
        if not grasps:
            return None  # nothing the script can lift: the policy as evaluated
        pos = torch.tensor(np.array([g.position for g in grasps]), dtype=torch.float32)
        quat = torch.tensor(np.array([g.quaternion for g in grasps]), dtype=torch.float32)
        copies = max(1, self.cfg.candidates // len(grasps))
        generator = torch.Generator().manual_seed(self.seed + len(self.log))
        near_p, near_q = perturbed_poses(pos, quat, copies - 1, NEAR_TRANSLATION, NEAR_ROTATION, generator)
        return torch.cat([pos, near_p.reshape(-1, 3)]), torch.cat([quat, near_q.reshape(-1, 4)])


def attempt_summary(log: list[dict[str, float]]) -> dict[str, Any]:
    """Means and medians of each logged quantity over the attempts."""
    out: dict[str, Any] = {"attempts": len(log)}
    for key in ("best_value", "top_median_value", "distance_to_object_m", "started_at_demonstrations"):
        a = np.array([row[key] for row in log], dtype=np.float64)
        out[key] = {"mean": float(a.mean()), "median": float(np.median(a))} if a.size else None
    return out


def policy_diagnostics(
    model: GraspValueModel,
    cfg: PolicyConfig,
    scenarios: list[str],
    scenes: int,
    seed: int,
    *,
    width: int,
    height: int,
    scene_seed: int,
    ycb_root: str | None = None,
    starts: tuple[str, ...] = ("uniform_start", "demonstration_start"),
    workers: int = 1,
) -> dict[str, Any]:
    """The policy from uniform candidates and from verified grasps (`starts`) on the same
    episodes: each one's evaluation result (`evaluate_scenarios`) with `per_attempt` means of its
    planners' logs, gathered in episode order."""
    from shared.evaluation.episode import evaluate_scenarios

    out = {}
    kinds: dict[str, type[InspectingPlanner]] = {
        "uniform_start": InspectingPlanner,
        "demonstration_start": DemonstrationStartPlanner,
    }
    for name, kind in ((n, kinds[n]) for n in starts):
        logs: dict[tuple[str, int, int], list] = {}

        def factory(s: int, kind: type[InspectingPlanner] = kind) -> InspectingPlanner:
            return kind(model, cfg, s)

        result = evaluate_scenarios(
            scenarios,
            scenes,
            1,
            factory,
            seed,
            width=width,
            height=height,
            ycb_root=ycb_root,
            scene_seed=scene_seed,
            workers=workers,
            on_planner_log=logs.__setitem__,
        )
        order = [(e["scenario"], e["scene"], e["repeat"]) for e in result["episodes"]]
        out[name] = {**result, "per_attempt": attempt_summary([row for key in order for row in logs.get(key, [])])}
    return out
