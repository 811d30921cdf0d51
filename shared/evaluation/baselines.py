"""Planners without a grasp model, to stand beside the models in every grasping table.

- `random`: one pose drawn from the implicit policy's own initial distribution (position uniform
  in the workspace box, rotation uniform), no model. A grasp model below it is a bug.
- `scripted`: the demonstration planner of the training data (`scenarios.demonstrations`), on the
  live scene's ground truth: the objects' true poses and shapes, and a try in simulation of each
  candidate before it commits (the world is restored after each try). Objects are taken top
  first. An upper bound of what the gripper can do in these scenes, not a fair competitor.

(Cheap to import: the command line lists `BASELINES` without loading torch.)

Both are `PlannerFactory`s (`factory(seed) -> planner`); the scripted one is a `ScenePlanner`:
the episode tells it the live scene before each attempt.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.dataset.scene import CameraView
from shared.evaluation.episode_types import PlannedGrasp, Planner, PlannerFactory
from shared.geometry import Pose
from shared.geometry.workspace import Workspace

BASELINES = ("random", "scripted")


def random_planner_factory(box: Workspace = Workspace()) -> PlannerFactory:
    """factory(seed) -> planner(views): each attempt one uniformly random pose in `box`."""
    import torch

    from shared.grasp.poses import uniform_poses

    def factory(seed: int) -> Planner:
        generator = torch.Generator().manual_seed(seed)

        def planner(views: list[CameraView]) -> PlannedGrasp:
            pos, quat = uniform_poses(1, box, generator, dtype=torch.float64)
            return PlannedGrasp(Pose(pos[0].numpy(), quat[0].numpy()))

        return planner

    return factory


@dataclass
class ScriptedPlanner:
    """The demonstration planner on the episode's live scene (set by `see` before each attempt)."""

    seed: int
    scene: object | None = None  # shared.evaluation.episode.EpisodeScene
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def see(self, scene: object) -> None:
        self.scene = scene

    def __call__(self, views: list[CameraView]) -> PlannedGrasp:
        from scenarios.demonstrations import demonstrate

        scene = self.scene
        if scene is None:
            raise RuntimeError("the scripted planner was not shown the scene")
        world = scene.world  # type: ignore[attr-defined]
        objects = sorted(world.objects, key=lambda o: -world.pose(o.body).position[2])  # top first
        for obj in objects:
            demo, _ = demonstrate(world, obj, scene.objects[obj.index], scene.ycb, self.rng)  # type: ignore[attr-defined]
            if demo is not None:
                return PlannedGrasp(demo.grasp)
        # no candidate of any object lifts it: an attempt at the top object's own pose (it fails,
        # and the episode goes on to its 2n attempts as it would for any planner that cannot grasp)
        return PlannedGrasp(world.pose(objects[0].body))


def scripted_planner_factory() -> PlannerFactory:
    return lambda seed: ScriptedPlanner(seed)


def baseline_factory(name: str) -> PlannerFactory:
    if name == "random":
        return random_planner_factory()
    if name == "scripted":
        return scripted_planner_factory()
    raise ValueError(f"unknown baseline {name!r}; valid: {', '.join(BASELINES)}")
