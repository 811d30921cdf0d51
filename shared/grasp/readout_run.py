"""A grasp-value training run in a run directory: config, metrics.jsonl, checkpoints, resume.

Layout (as for the backbone, shared/nerf/backbone_run.py): `config.json`, `metrics.jsonl` (one line per
logging step), `checkpoints/step-NNNNNNN.{safetensors,json}` plus `.optimizer.safetensors`, and
`model.safetensors` (+ `.json`): the final, self-contained grasp model.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.grasp import VARIANTS, GraspTrainConfig
from shared.config.presets import Preset
from shared.dataset.reader import fingerprint
from shared.engine.rundir import start_or_resume
from shared.engine.training import EpochLoader, LoopConfig, TrainingRun, step_generator, steps_per_epoch
from shared.grasp.data import GraspSampleDataset
from shared.grasp.model import GraspValueModel, load_grasp_model, save_grasp_model
from shared.grasp.train import make_optimizer, training_step
from shared.nerf.build import build_model, default_device
from shared.nerf.checkpoints import load_backbone
from shared.nerf.vit import PROVENANCE_KEYS, weights_provenance

log = logging.getLogger(__name__)


def _initial_model(
    variant: str,
    views: int,
    preset: Preset,
    backbone: Path | None,
    vit_weights: Path | None,
    seed: int,
    clip_dim: int = 512,
) -> tuple[GraspValueModel, dict]:
    if variant == "base":
        net, report = build_model(preset, vit_weights, seed)
        info: dict[str, Any] = {"backbone": None, **weights_provenance(report)}
    else:
        if backbone is None:
            raise UserError(f"--variant {variant} freezes a trained backbone: give it with --backbone")
        net, sidecar = load_backbone(backbone)
        if net.cfg.to_dict() != preset.nerf.to_dict():
            log.warning("the backbone's configuration differs from preset %s's; using the backbone's", preset.name)
        info = {
            "backbone": str(backbone),
            "backbone_step": sidecar.get("step", sidecar.get("round")),
            **{k: sidecar.get(k) for k in PROVENANCE_KEYS},  # the backbone's ViT, as its sidecar says
            "vit_pretrained": bool(sidecar.get("vit_pretrained")),
        }
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 1)
        model = GraspValueModel.create(net, views, variant, clip_dim=clip_dim)
    if model.frozen_backbone:
        model.freeze_backbone()
    return model, info


class _GraspCheckpoints:
    def __init__(self, model: GraspValueModel, sidecar: dict, device: torch.device):
        self.model, self.sidecar, self.device = model, sidecar, device

    def save(self, stem: Path, step: int) -> Path:
        return save_grasp_model(stem, self.model, {**self.sidecar, "step": step})

    def load(self, path: Path) -> dict:
        loaded, sidecar = load_grasp_model(path, self.device)
        self.model.readout.load_state_dict(loaded.readout.state_dict())
        self.model.backbone.load_state_dict(loaded.backbone.state_dict())
        return sidecar


def train_grasp_run(
    data: list[Path],
    variant: str,
    views: int,
    preset: Preset,
    run_dir: Path,
    *,
    backbone: Path | None = None,
    steps: int | None = None,
    resume: bool = False,
    seed: int | None = None,
    vit_weights: Path | None = None,
    clip_model: str | None = None,
    other_objects: str = "negatives",
    device: torch.device | None = None,
) -> Path:
    """Train (or resume) a grasp value model; returns the final model file. The clip variant needs
    `clip_model` (a CLIPModel directory or hub id: shared.language.clip.load_clip)."""
    _check_variant(variant, clip_model)
    device = device or default_device()
    seed_given, seed = seed is not None, seed or 0
    cfg = preset.grasp
    clip = None
    if clip_model is not None:
        from shared.language.clip import load_clip

        clip = load_clip(clip_model, device)
    dataset = GraspSampleDataset(data, views, seed, clip=clip, other_objects=other_objects)
    fingerprints = [fingerprint(p) for p in data]
    fresh = _run_settings(preset, cfg, variant, views, seed, data, fingerprints, steps, backbone, vit_weights)
    fresh["clip_model"] = clip.source if clip else None
    fresh["other_objects"] = other_objects if clip else None
    matching = ("data_fingerprints", "views", "preset", "variant", "clip_model", "other_objects")
    given = {"total_steps": ("--steps", steps), "seed": ("--seed", seed if seed_given else None)}
    config = start_or_resume(run_dir, resume, fresh, matching, "data, --views, --preset or --variant", given)
    total, seed = config["total_steps"], config["seed"]
    dataset.seed = seed
    stored = {k: Path(config[k]) if config[k] else None for k in ("backbone", "vit_weights")}
    model, info = _initial_model(
        variant, views, preset, stored["backbone"], stored["vit_weights"], seed, clip.dim if clip else 512
    )
    if clip is not None:
        info.update(clip_model=clip.source, other_objects=other_objects)
        atomic_write_json(run_dir / "prompts.json", {"seed": seed, "scenes": dataset.prompts()})
    model.to(device)
    optimizer = make_optimizer(model, cfg)
    checkpoints = _GraspCheckpoints(
        model, {"preset": preset.name, "total_steps": total, "data_fingerprints": fingerprints, **info}, device
    )
    per_epoch = steps_per_epoch(len(dataset), cfg.batch_size, drop_last=True)  # whole batches only
    pictures = None if variant == "clip" else lambda: _landscape_pictures(model, data[0])  # clip's needs a prompt
    run = TrainingRun(run_dir, _loop_config(cfg, total, per_epoch, variant, pictures), optimizer, checkpoints)
    if resume:
        run.resume()
    step_fn = lambda batch, step: training_step(  # noqa: E731
        model, optimizer, batch, cfg, step_generator(seed, step, device), device
    )
    step = run.run(EpochLoader(dataset, cfg.batch_size, cfg.workers, seed, drop_last=True).epoch, step_fn)
    return checkpoints.save(run_dir / "model", step)


def _check_variant(variant: str, clip_model: str | None) -> None:
    if variant not in VARIANTS:
        raise UserError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
    if (variant == "clip") != (clip_model is not None):
        raise UserError("--clip-model goes with --variant clip, and --variant clip needs it")


def _landscape_pictures(model: GraspValueModel, data: Path) -> dict:
    """The value around the first training scene's first demonstration, in the gripper's x-y plane
    and about its x and y axes: the pictures TensorBoard shows at each checkpoint."""
    from shared.dataset import DatasetReader
    from shared.grasp.landscape import landscape_image, scene_landscapes

    reader = DatasetReader(data)
    try:
        result, _, _ = scene_landscapes(model, reader, 0, pairs=(("t_x", "t_y"), ("r_x", "r_y")))
    except UserError:  # its first scene has no demonstration: no picture
        return {}
    finally:
        reader.close()
    return {f"landscape/{a}-{b}": landscape_image(grid) for (a, b), grid in result.items()}


def _run_settings(
    preset: Preset,
    cfg: GraspTrainConfig,
    variant: str,
    views: int,
    seed: int,
    data: list[Path],
    fingerprints: list[dict],
    steps: int | None,
    backbone: Path | None,
    vit_weights: Path | None,
) -> dict:
    return {
        "preset": preset.name,
        "variant": variant,
        "views": views,
        "seed": seed,
        "data": [str(p) for p in data],
        "data_fingerprints": fingerprints,
        "total_steps": steps or cfg.steps,
        "train": asdict(cfg),
        "backbone": str(backbone) if backbone else None,
        "vit_weights": str(vit_weights) if vit_weights else None,
    }


def _loop_config(cfg: GraspTrainConfig, total: int, per_epoch: int, variant: str, pictures=None) -> LoopConfig:
    return LoopConfig(
        total,
        per_epoch,
        cfg.log_every,
        cfg.checkpoint_every,
        f"train-grasp {variant}",
        postfix=(("loss", ".3f"),),
        pictures=pictures,
    )
