"""The stages the thesis's studies share: their data, a locally trained backbone, novel-view
scores, a grasp model, simulated grasping with a named policy, a value landscape.

Each writes its result file (atomically) and returns what the next stage needs; a study
(federated.py, views.py, variants.py) orders them as `Study.stage`s, so a resume skips the
ones whose result exists.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from shared.base.files import atomic_write_json
from shared.config.presets import Preset
from shared.config.scenario_names import SCENARIOS
from shared.nerf.schedule import EpochSchedule
from shared.studies.grown_evaluation import scene_counts

TEST_SEED, DEMO_SEED = 1, 2  # training data uses seed 0; test scenes and demonstrations are other scenes


@dataclass(frozen=True)
class Setup:
    """What every stage of a study shares: the scale, the YCB objects, the ViT's initial weights."""

    preset: Preset
    ycb_root: str | None = None
    vit_weights: Path | None = None  # timm-format ViT (shared.nerf.vit); None: random initialisation
    # processes that play an evaluation's episodes (`shared.evaluation.workers`); not a setting a
    # resumed study must match: the outcomes are the same for any number
    workers: int | str = 1

    def settings(self) -> dict:
        """What a resumed study must match (kept in its marker file)."""
        return {"preset": self.preset.name, "vit_weights": str(self.vit_weights) if self.vit_weights else None}


def render_test_sets(setup: Setup, data: Path) -> dict[str, str]:
    """Per scenario, the novel-view test scenes (thesis table 3.2's 3 source and 6 target views)."""
    from scenarios.dataset import RenderJob, render_dataset

    p, tests = setup.preset, {}
    data.mkdir(parents=True, exist_ok=True)
    for s in SCENARIOS:
        path = data / f"test-{s}.mcap"
        if not path.exists():
            scenes = p.render.test_scenes
            render_dataset(
                RenderJob(
                    s, path, p, seed=TEST_SEED, scenes=scenes, test_views=True, demos=False, ycb_root=setup.ycb_root
                )
            )
        tests[s] = str(path)
    return tests


def render_demonstrations(setup: Setup, path: Path, seed: int) -> str:
    """prism-simple training scenes with grasp demonstrations (what the grasp models learn from)."""
    from scenarios.dataset import RenderJob, render_dataset

    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        render_dataset(RenderJob("prism-simple", path, setup.preset, seed=seed, ycb_root=setup.ycb_root))
    return str(path)


def train_local_backbone(
    setup: Setup,
    data: list[Path],
    views: int,
    run: Path,
    out: Path,
    kind: str,
    epochs: int | None = None,
    epoch_checkpoints: bool = False,
    seed: int = 0,
    schedule: EpochSchedule | None = None,
) -> dict:
    """An mVNeRF backbone trained on one machine, for `epochs` passes over `data` (the comparison's
    pool: as many as the federations have rounds, the thesis matches global epochs) or else for the
    preset's steps (`train-nerf`'s default; thesis 3.3.1: 500k steps); its description goes to `out`.
    `seed` and `schedule` as `train_run`'s (a budget's trunk or branch: `shared.studies.budgets`)."""
    from shared.nerf.backbone_run import train_run

    run.mkdir(parents=True, exist_ok=True)
    final = train_run(
        data,
        views,
        setup.preset,
        run,
        epochs=epochs,
        resume=(run / "config.json").exists(),
        vit_weights=setup.vit_weights,
        epoch_checkpoints=epoch_checkpoints,
        seed=seed,
        schedule=schedule,
    )
    length = {"epochs": epochs} if epochs is not None else {"steps": setup.preset.nerf_train.steps}
    result = {"checkpoint": str(final), "kind": kind, "views": views, "sites": 1, "seed": seed, **length}
    atomic_write_json(out, result)
    return result


def evaluate_nvs(backbone: dict, tests: dict[str, str], views: int, out: Path, renders: Path) -> dict:
    """PSNR / SSIM / LPIPS of `backbone` on every scenario's test views (1 view: the nearest source)."""
    import torch

    from shared.metrics.lpips import LpipsUnavailable, load_lpips
    from shared.nerf.build import default_device
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.evaluate import evaluate_dataset, summarise

    device = default_device()
    model, _ = load_backbone(Path(backbone["checkpoint"]), device)
    try:
        lpips_model, reason = load_lpips(None, device=device), None
    except LpipsUnavailable as e:
        lpips_model, reason = None, str(e)
    renders.mkdir(parents=True, exist_ok=True)
    per, scores = {}, []
    with torch.no_grad():
        for s in SCENARIOS:
            got = evaluate_dataset(model, Path(tests[s]), views, device, renders, lpips_model)
            per[s] = summarise(got, reason)["mean"]
            scores += got
    result = {
        "backbone": backbone["checkpoint"],
        "views": views,
        "scenarios": per,
        "mean": summarise(scores, reason)["mean"],
        "lpips_unavailable": reason,
    }
    atomic_write_json(out, result)
    return result


def train_grasp_model(setup: Setup, data: Path, variant: str, views: int, backbone: dict | None, run: Path) -> Path:
    """A grasp value model (shared.config.grasp.VARIANTS) on the demonstrations in `data`; the base
    variant trains its own backbone from the setup's ViT weights, the others freeze `backbone`."""
    from shared.grasp.readout_run import train_grasp_run

    run.mkdir(parents=True, exist_ok=True)
    return train_grasp_run(
        [data],
        variant,
        views,
        setup.preset,
        run,
        backbone=Path(backbone["checkpoint"]) if backbone else None,
        vit_weights=setup.vit_weights if variant == "base" else None,
        resume=(run / "config.json").exists(),
    )


def evaluate_grasping(setup: Setup, grasp_model: Path, policy: str, repeats: int, out: Path) -> dict:
    """Strict success and lifted-with-recovery in the four scenarios (the preset's scene counts),
    with `policy` (a thesis table 4.2 name or a file) over the preset's candidate count."""
    from shared.config.policy import load_policy_config, policy_path
    from shared.evaluation.model_planner import model_planner_factory
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    model, _ = load_grasp_model(grasp_model, default_device())
    cfg = load_policy_config(policy, setup.preset.policy)
    settings = {
        "grasp_model": str(grasp_model),
        "views": model.views,
        "policy_file": str(policy_path(policy)),
        "policy_name": policy,
        "policy": cfg.to_dict(),
    }
    return _evaluate(setup, model_planner_factory(model, cfg), repeats, out, settings)


def evaluate_baseline(setup: Setup, baseline: str, repeats: int, out: Path) -> dict:
    """The same scenes and repeats as `evaluate_grasping`, planned without a model
    (`shared.evaluation.baselines`: random poses, or the scripted planner on ground truth)."""
    from shared.evaluation.baselines import baseline_factory

    return _evaluate(setup, baseline_factory(baseline), repeats, out, {"baseline": baseline})


def journal_path(out: Path) -> Path:
    """Where an evaluation keeps its finished episodes until its result is written."""
    return out.with_name(out.name + ".episodes.jsonl")


def played_settings(setup: Setup, settings: dict, repeats: int) -> dict:
    """What an evaluation's episodes depend on (its journal's settings): the model or planner, the
    scenes, repeats, image size and planner seed."""
    p = setup.preset
    return {**settings, "scenes": scene_counts(p), "repeats": repeats, "width": p.render.width,
            "height": p.render.height, "seed": 0}  # fmt: skip


def reopen_evaluation(setup: Setup, out: Path) -> bool:
    """A finished evaluation `out` with fewer scenes than the setup's preset turned back into the
    journal of its next run (`grown_evaluation.reopen`); True when it was."""
    import json

    from shared.studies.grown_evaluation import reopen

    if not out.is_file():
        return False
    old = json.loads(out.read_text())["settings"]
    base = {k: v for k, v in old.items() if k not in ("scenes", "repeats")}
    played = played_settings(setup, base, old["repeats"])
    return reopen(out, old["scenes"], scene_counts(setup.preset), played, journal_path(out))


def _evaluate(setup: Setup, factory, repeats: int, out: Path, settings: dict) -> dict:
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.journal import EpisodeJournal
    from shared.evaluation.outcomes import RunningRates, save_evaluation
    from shared.evaluation.workers import describe, resolve_workers

    p = setup.preset
    scenes = scene_counts(p)
    settings = {**settings, "scenes": scenes, "repeats": repeats}
    width, height = p.render.width, p.render.height
    # episodes finished before a kill (or of the scenes a grown evaluation had) are not played again
    journal = EpisodeJournal(journal_path(out), played_settings(setup, settings, repeats))
    if journal.stale:
        print(f"evaluation {out.name}: its journal holds another evaluation's episodes; playing all", file=sys.stderr)
    rates = RunningRates(out)  # TensorBoard, as it goes
    workers = resolve_workers(setup.workers, sum(scenes.values()) * repeats - len(journal))
    if workers > 1:
        print(f"evaluation {out.name}: {describe(workers)}", file=sys.stderr)
    result = evaluate_scenarios(
        list(SCENARIOS),
        scenes,
        repeats,
        factory,
        0,
        width=width,
        height=height,
        ycb_root=setup.ycb_root,
        journal=journal,
        on_outcome=rates,
        workers=workers,
    )
    rates.close()
    result["settings"] = settings
    save_evaluation(out, result)  # the per-object outcomes beside `out`, for paired comparisons
    journal.remove()
    return result


def draw_landscape(grasp_model: Path, demos: Path, out: Path, title: str) -> Path:
    """Grasp values around the first demonstrated grasp of `demos`, seen from its first three views
    (thesis figure 3.14); returns the PNG."""
    import torch

    from shared.dataset import DatasetReader
    from shared.grasp.landscape import landscapes, save_landscapes
    from shared.grasp.model import load_grasp_model, observation_value_fn
    from shared.nerf.data import view_tensors

    model, _ = load_grasp_model(grasp_model)
    reader = DatasetReader(demos)
    scene = next(sc for sc in (reader.scene(i, views=[0, 1, 2]) for i in range(len(reader))) if sc.demos)
    t = view_tensors(scene.views)
    fn = observation_value_fn(model, t["images"], t["K"], t["camera_from_world"])
    g = scene.demos[0].grasp
    pairs = (("t_x", "t_y"), ("t_x", "t_z"), ("t_y", "t_z"), ("r_x", "r_y"), ("t_z", "r_z"))
    result = landscapes(
        fn,
        torch.tensor(g.position, dtype=torch.float32),
        torch.tensor(g.quaternion, dtype=torch.float32),
        pairs=pairs,
        resolution=15,
    )
    save_landscapes(result, out, title)
    return out / "landscapes.png"
