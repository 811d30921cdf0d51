"""The implicit policy on a grasp model as an episode's planner (`shared.evaluation.episode`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.config.policy import PolicyConfig
from shared.evaluation.episode_types import PlannedGrasp, PlannerFactory
from shared.geometry import Pose
from shared.grasp.model import GraspValueModel
from shared.grasp.planning import plan_grasps
from shared.language.clip import Clip
from shared.nerf.data import view_tensors


def planned_from_ranked(ranked: Any, keep: int = 32) -> PlannedGrasp:
    """A `PlannedGrasp` from the policy's `RankedGrasps`: execute the best, keep the top `keep`."""
    if len(ranked) == 0:
        raise ValueError("the policy returned no candidates")
    positions = ranked.positions[:keep].detach().cpu().double().numpy()
    quaternions = ranked.quaternions[:keep].detach().cpu().double().numpy()
    values = ranked.values[:keep].detach().cpu().double().numpy()
    candidates = np.concatenate([positions, quaternions], axis=1)
    return PlannedGrasp(Pose.from_array(candidates[0]), candidates, values)


def model_planner_factory(
    model: GraspValueModel, cfg: PolicyConfig, keep: int = 32, compile: bool = False
) -> PlannerFactory:
    """factory(seed) -> planner(views): the policy on this model's value, seeded per episode
    (`compile`: its value step under torch.compile, `plan_grasps`)."""

    def factory(seed: int):
        def planner(views):
            t = view_tensors(views)
            ranked = plan_grasps(model, t["images"], t["K"], t["camera_from_world"], cfg, seed, compile=compile)
            return planned_from_ranked(ranked, keep)

        return planner

    return factory


def prompt_planner_factory(model: GraspValueModel, clip: Clip, cfg: PolicyConfig, compile: bool = False):
    """factory(seed) -> plan(views, prompt) -> Pose: the policy on a clip model's value for the prompt."""
    from shared.grasp.language import observation_language

    def factory(seed: int):
        def plan(views, prompt) -> Pose:
            t = view_tensors(views)
            device = next(model.parameters()).device
            lang = observation_language(clip, t["images"].to(device), t["K"], t["camera_from_world"], prompt.query)
            ranked = plan_grasps(
                model, t["images"], t["K"], t["camera_from_world"], cfg, seed, language=lang, compile=compile
            )
            return planned_from_ranked(ranked, 1).pose

        return plan

    return factory
