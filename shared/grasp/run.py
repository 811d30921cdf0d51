"""A grasp-value training run in a run directory: config, metrics.jsonl, checkpoints, resume.

Layout (as for the backbone, shared/nerf/run.py): `config.json`, `metrics.jsonl` (one line per
logging step), `checkpoints/step-NNNNNNN.{safetensors,json}` plus `.optimizer.safetensors`, and
`model.safetensors` (+ `.json`): the final, self-contained grasp model.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from shared.config.grasp import VARIANTS
from shared.dataset.reader import fingerprint
from shared.errors import UserError
from shared.grasp.data import GraspSampleDataset
from shared.grasp.model import GraspValueModel, load_grasp_model, save_grasp_model
from shared.grasp.train import make_optimizer, training_step
from shared.nerf.checkpoints import load_backbone
from shared.nerf.run import build_model, default_device
from shared.presets import Preset
from shared.rundir import (
    latest_checkpoint,
    restore_optimizer_of,
    save_optimizer,
    start_or_resume,
    truncate_metrics,
)

log = logging.getLogger(__name__)


def _initial_model(variant: str, views: int, preset: Preset, backbone: Path | None, vit_weights: Path | None,
                   seed: int) -> tuple[GraspValueModel, dict]:
    if variant == "base":
        net, report = build_model(preset, vit_weights, seed)
        info = {"backbone": None, "vit_pretrained": report is not None}
    else:
        if backbone is None:
            raise UserError(f"--variant {variant} freezes a trained backbone: give it with --backbone")
        net, sidecar = load_backbone(backbone)
        if net.cfg.to_dict() != preset.nerf.to_dict():
            log.warning("the backbone's configuration differs from preset %s's; using the backbone's", preset.name)
        info = {"backbone": str(backbone), "backbone_step": sidecar.get("step", sidecar.get("round")),
                "vit_pretrained": bool(sidecar.get("vit_pretrained"))}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 1)
        model = GraspValueModel.create(net, views, variant)
    if model.frozen_backbone:
        model.freeze_backbone()
    return model, info


def train_grasp_run(data: list[Path], variant: str, views: int, preset: Preset, run_dir: Path, *,
                    backbone: Path | None = None, steps: int | None = None, resume: bool = False, seed: int = 0,
                    vit_weights: Path | None = None, device: torch.device | None = None) -> Path:
    """Train (or resume) a grasp value model; returns the final model file."""
    if variant not in VARIANTS:
        raise UserError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
    device = device or default_device()
    cfg = preset.grasp
    dataset = GraspSampleDataset(data, views, seed)
    fingerprints = [fingerprint(p) for p in data]
    fresh = {"preset": preset.name, "variant": variant, "views": views, "seed": seed, "data": [str(p) for p in data],
             "data_fingerprints": fingerprints, "total_steps": steps or cfg.steps, "train": asdict(cfg),
             "backbone": str(backbone) if backbone else None, "vit_weights": str(vit_weights) if vit_weights else None}
    config = start_or_resume(run_dir, resume, fresh, ("data_fingerprints", "views", "preset", "variant"),
                             "data, --views, --preset or --variant")
    total, seed = config["total_steps"], config["seed"]
    dataset.seed = seed
    model, info = _initial_model(variant, views, preset, Path(config["backbone"]) if config["backbone"] else None,
                                 Path(config["vit_weights"]) if config["vit_weights"] else None, seed)
    model.to(device)
    optimizer = make_optimizer(model, cfg)
    step = 0
    latest = latest_checkpoint(run_dir) if resume else None
    if resume and latest is None:
        truncate_metrics(run_dir / "metrics.jsonl", 0)
    if latest is not None:
        loaded, sidecar = load_grasp_model(latest, device)
        model.readout.load_state_dict(loaded.readout.state_dict())
        model.backbone.load_state_dict(loaded.backbone.state_dict())
        restore_optimizer_of(latest, optimizer)
        step = int(sidecar["step"])
        truncate_metrics(run_dir / "metrics.jsonl", step)
        log.info("resuming %s at step %d of %d", run_dir, step, total)

    extra = {"preset": preset.name, "total_steps": total, "data_fingerprints": fingerprints, **info}
    per_epoch = max(1, len(dataset) // cfg.batch_size)
    metrics = open(run_dir / "metrics.jsonl", "a")
    window: list[dict] = []
    bar = tqdm(total=total, initial=step, desc=f"train-grasp {variant}", unit="step", disable=None)

    def checkpoint(at: int) -> Path:
        stem = run_dir / "checkpoints" / f"step-{at:07d}"
        save_optimizer(stem, optimizer, at)
        return save_grasp_model(stem, model, {**extra, "step": at})

    try:
        while step < total:
            epoch, start_batch = divmod(step, per_epoch)
            dataset.epoch = epoch
            order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
            batches = [order[i * cfg.batch_size:(i + 1) * cfg.batch_size].tolist() for i in range(per_epoch)]
            loader = DataLoader(dataset, batch_sampler=batches[start_batch:], num_workers=cfg.workers)
            for batch in loader:
                generator = torch.Generator(device=device).manual_seed(seed * 1_000_003 + step)
                stats = training_step(model, optimizer, batch, cfg, generator, device)
                step += 1
                window.append(stats)
                bar.update(1)
                if step % cfg.log_every == 0 or step == total:
                    line = {"step": step, "epoch": epoch, **{k: sum(s[k] for s in window) / len(window) for k in window[0]}}
                    metrics.write(json.dumps(line) + "\n")
                    metrics.flush()
                    bar.set_postfix(loss=f"{line['loss']:.3f}")
                    window.clear()
                if step % cfg.checkpoint_every == 0 and step < total:
                    checkpoint(step)
                if step >= total:
                    break
        checkpoint(step)
        final = save_grasp_model(run_dir / "model", model, {**extra, "step": step})
    finally:
        bar.close()
        metrics.close()
    return final
