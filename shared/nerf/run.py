"""A local (pool) training run in a run directory: config, metrics.jsonl, checkpoints, resume.

Layout: `config.json` (resolved settings), `metrics.jsonl` (one line per logging step),
`checkpoints/step-NNNNNNN.{safetensors,json}` plus `.optimizer.safetensors`, and `model.safetensors`
(+ `.json`), the final backbone.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict
from pathlib import Path

import torch
from tqdm import tqdm

from shared.dataset.reader import fingerprint
from shared.nerf.checkpoints import load_backbone, save_backbone
from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.train import make_optimizer, steps_per_epoch, train_epoch
from shared.nerf.vit import load_timm_weights
from shared.presets import Preset
from shared.rundir import (
    latest_checkpoint,
    restore_optimizer_of,
    save_optimizer,
    start_or_resume,
    truncate_metrics,
)

log = logging.getLogger(__name__)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def build_model(preset: Preset, vit_weights: Path | None, seed: int = 0) -> tuple[MVNeRF, dict | None]:
    """A freshly initialised backbone (initialisation drawn from `seed`), with pretrained ViT weights if given."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MVNeRF(preset.nerf)
    if vit_weights is None:
        log.warning("ViT: no pretrained weights given (--vit-weights); the ViT starts from random initialisation")
        return model, None
    return model, load_timm_weights(model.encoder.vit, vit_weights)


def train_run(data: list[Path], views: int, preset: Preset, run_dir: Path, *, steps: int | None = None,
              epochs: int | None = None, resume: bool = False, seed: int = 0, vit_weights: Path | None = None,
              device: torch.device | None = None) -> Path:
    """Train (or resume) a backbone; returns the final model checkpoint."""
    device = device or default_device()
    cfg = preset.nerf_train
    dataset = ViewSampleDataset(data, num_sources=views, seed=seed)
    per_epoch = steps_per_epoch(dataset, cfg.batch_size)
    fingerprints = [fingerprint(p) for p in data]
    total = steps if steps is not None else (epochs * per_epoch if epochs is not None else cfg.steps)
    fresh = {"preset": preset.name, "views": views, "seed": seed, "data": [str(p) for p in data],
             "data_fingerprints": fingerprints, "total_steps": total, "steps_per_epoch": per_epoch,
             "train": asdict(cfg), "nerf": preset.nerf.to_dict(), "vit_weights": str(vit_weights) if vit_weights else None}
    config = start_or_resume(run_dir, resume, fresh, ("data_fingerprints", "views", "preset"), "data, --views or --preset")
    total, seed = config["total_steps"], config["seed"]  # a resumed run keeps its own seed and length
    dataset.seed = seed

    model, vit_report = build_model(preset, Path(config["vit_weights"]) if config["vit_weights"] else None, seed)
    model.to(device)
    optimizer = make_optimizer(model, cfg)
    step = 0
    latest = latest_checkpoint(run_dir) if resume else None
    if resume and latest is None:
        truncate_metrics(run_dir / "metrics.jsonl", 0)
    if latest is not None:
        loaded, sidecar = load_backbone(latest, device)
        model.load_state_dict(loaded.state_dict())
        restore_optimizer_of(latest, optimizer)
        step = sidecar["step"]
        truncate_metrics(run_dir / "metrics.jsonl", step)
        log.info("resuming %s at step %d of %d", run_dir, step, total)

    sidecar_base = {"preset": preset.name, "views": views, "total_steps": total, "data_fingerprints": fingerprints,
                    "vit_weights": config["vit_weights"], "vit_pretrained": vit_report is not None}
    metrics = open(run_dir / "metrics.jsonl", "a")
    window: list[dict] = []
    bar = tqdm(total=total, initial=step, desc="train-nerf", unit="step", disable=None)

    def checkpoint(at: int, epoch: int) -> None:
        stem = run_dir / "checkpoints" / f"step-{at:07d}"
        save_optimizer(stem, optimizer, at)
        save_backbone(stem, model, {**sidecar_base, "step": at, "epoch": epoch})

    def on_step(at: int, stats: dict) -> None:
        window.append(stats)
        bar.update(1)
        if at % cfg.log_every == 0 or at == total:
            line = {"step": at, "epoch": at // per_epoch, **{k: sum(s[k] for s in window) / len(window) for k in window[0]}}
            line["rays_per_second"] = cfg.rays_per_sample * cfg.batch_size * len(window) / max(
                1e-9, sum(s["data_seconds"] + s["compute_seconds"] for s in window))
            metrics.write(json.dumps(line) + "\n")
            metrics.flush()
            bar.set_postfix(loss=f"{line['loss']:.4f}", psnr=f"{line['psnr_fine']:.1f}")
            window.clear()
        if at % cfg.checkpoint_every == 0 and at < total:
            checkpoint(at, at // per_epoch)

    try:
        while step < total:
            epoch, start_batch = divmod(step, per_epoch)
            result = train_epoch(model, optimizer, dataset, cfg, epoch=epoch, global_step=step, total_steps=total,
                                 seed=seed, device=device, start_batch=start_batch, max_steps=total - step, on_step=on_step)
            step += result.steps
        checkpoint(step, step // per_epoch)
        final = save_backbone(run_dir / "model", model, {**sidecar_base, "step": step, "epoch": step // per_epoch})
    finally:
        bar.close()
        metrics.close()
    return final
