"""The comparison's diagnosis of each grasp model (what `fedgrasp diagnose` measures): is the value
right (held-out demonstrations ranked against negatives, and the ascent started at them), is the
policy right (success from uniform candidates and from verified grasps, on the same episodes)."""

from __future__ import annotations

from pathlib import Path

from shared.base.files import atomic_write_json
from shared.evaluation import seed_streams
from shared.studies.stages import Setup

DIAGNOSIS_SEED = 3  # held-out demonstration scenes: not training's (0), the tests' (1), the demonstrations' (2)
POLICY_STARTS = ("uniform_start", "demonstration_start")
DIAGNOSIS_SCENE_SEED = seed_streams.DIAGNOSIS  # the episodes' scenes: a stream of their own (seed_streams)


def render_diagnosis_data(setup: Setup, path: Path) -> str:
    """prism-simple scenes with demonstrations that no model trains on."""
    from scenarios.dataset import RenderJob, render_dataset

    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        scenes = setup.preset.compare.diagnosis_data_scenes
        render_dataset(
            RenderJob("prism-simple", path, setup.preset, seed=DIAGNOSIS_SEED, scenes=scenes, ycb_root=setup.ycb_root)
        )
    return str(path)


def diagnose_model(
    setup: Setup, grasp_model: Path, policy: str, data: Path, starts: tuple[str, ...] = POLICY_STARTS
) -> dict:
    """The value's diagnosis on `data` and, with the preset's diagnosis episodes, the policy's from `starts`."""
    from shared.config.policy import load_policy_config
    from shared.evaluation.inspecting_planner import policy_diagnostics
    from shared.evaluation.workers import resolve_workers
    from shared.grasp.held_out_value import demonstration_diagnostics
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    p = setup.preset
    model, _ = load_grasp_model(grasp_model, default_device())
    cfg = load_policy_config(policy, p.policy)
    episodes = p.compare.diagnosis_episodes
    return {
        "value": demonstration_diagnostics(model, [data], cfg),
        "policy": policy_diagnostics(
            model,
            cfg,
            ["prism-simple"],
            episodes,
            0,
            width=p.render.width,
            height=p.render.height,
            scene_seed=DIAGNOSIS_SCENE_SEED,
            ycb_root=setup.ycb_root,
            starts=starts,
            workers=resolve_workers(setup.workers, episodes),
        )
        if episodes
        else None,
        "settings": {"grasp_model": str(grasp_model), "data": str(data), "policy": cfg.to_dict()},
    }


def diagnose(setup: Setup, grasp_model: Path, policy: str, data: Path, out: Path) -> dict:
    result = diagnose_model(setup, grasp_model, policy, data)
    atomic_write_json(out, result)
    return result
