"""A local (pool) training run in a run directory: config, metrics.jsonl, checkpoints, resume.

Layout: `config.json` (resolved settings), `metrics.jsonl` (one line per logging step),
`checkpoints/step-NNNNNNN.{safetensors,json}` plus `.optimizer.safetensors`, and `model.safetensors`
(+ `.json`), the final backbone.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from pathlib import Path

import torch

from shared.config.nerf import TrainConfig
from shared.config.presets import Preset
from shared.dataset.reader import fingerprint
from shared.engine.rundir import start_or_resume
from shared.engine.training import LoopConfig, TrainingRun
from shared.nerf.build import build_model, default_device
from shared.nerf.checkpoints import load_backbone, save_backbone
from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.schedule import EpochSchedule, Schedule
from shared.nerf.train import epoch_loader, epoch_steps, make_optimizer, step_function
from shared.nerf.vit import weights_provenance

log = logging.getLogger(__name__)


class _BackboneCheckpoints:
    def __init__(self, model: MVNeRF, sidecar: dict, per_epoch: int, device: torch.device):
        self.model, self.sidecar, self.per_epoch, self.device = model, sidecar, per_epoch, device

    def save(self, stem: Path, step: int) -> Path:
        return save_backbone(stem, self.model, {**self.sidecar, "step": step, "epoch": step // self.per_epoch})

    def load(self, path: Path) -> dict:
        loaded, sidecar = load_backbone(path, self.device)
        self.model.load_state_dict(loaded.state_dict())
        return sidecar


def train_run(
    data: list[Path],
    views: int,
    preset: Preset,
    run_dir: Path,
    *,
    steps: int | None = None,
    epochs: int | None = None,
    resume: bool = False,
    seed: int | None = None,
    vit_weights: Path | None = None,
    device: torch.device | None = None,
    epoch_checkpoints: bool = False,
    schedule: EpochSchedule | None = None,
) -> Path:
    """Train (or resume) a backbone; returns the final model checkpoint. `epoch_checkpoints`: a
    checkpoint at every epoch's end, so epoch e's model can be read back. `schedule`: warm-up and
    drop as in runs of other lengths (`shared.studies.budgets`); default the plain one of this run."""
    device = device or default_device()
    seed_given, seed = seed is not None, seed or 0
    cfg = preset.nerf_train
    dataset = ViewSampleDataset(data, num_sources=views, seed=seed)
    per_epoch = epoch_steps(dataset, cfg)
    fingerprints = [fingerprint(p) for p in data]
    total = steps if steps is not None else (epochs * per_epoch if epochs is not None else cfg.steps)
    steps_schedule = (schedule.in_steps(per_epoch) if schedule else Schedule.plain(total)).to_dict()
    fresh = {
        **_run_settings(preset, views, seed, data, fingerprints, vit_weights),
        "total_steps": total,
        "steps_per_epoch": per_epoch,
        "epoch_checkpoints": epoch_checkpoints,
        "schedule": steps_schedule,
    }
    given = {
        "total_steps": (
            "--steps" if steps is not None else "--epochs (in steps)",
            steps is not None or epochs is not None,
        ),
        "seed": ("--seed", seed_given),
        "schedule": ("the schedule", schedule is not None),
    }
    config = _start(run_dir, resume, fresh, given)
    total, seed = config["total_steps"], config["seed"]  # a resumed run keeps its own seed and length
    dataset.seed = seed

    model, vit_report = build_model(preset, Path(config["vit_weights"]) if config["vit_weights"] else None, seed)
    model.to(device)
    optimizer = make_optimizer(model, cfg)
    sidecar = {"preset": preset.name, "views": views, "total_steps": total, "data_fingerprints": fingerprints}
    sidecar |= weights_provenance(vit_report)
    checkpoints = _BackboneCheckpoints(model, sidecar, per_epoch, device)
    every = per_epoch if config.get("epoch_checkpoints") else cfg.checkpoint_every
    loop = replace(_loop_config(cfg, total, per_epoch, every), pictures=lambda: _first_view(model, data[0], views))
    run = TrainingRun(run_dir, loop, optimizer, checkpoints)
    if resume:
        run.resume()
    run_schedule = Schedule.from_dict(config["schedule"]) if config.get("schedule") else Schedule.plain(total)
    step_fn = step_function(model, optimizer, cfg, seed=seed, total_steps=total, device=device, schedule=run_schedule)
    step = run.run(epoch_loader(dataset, cfg, seed).epoch, step_fn)
    return checkpoints.save(run_dir / "model", step)


def _start(run_dir: Path, resume: bool, fresh: dict, given: dict[str, tuple[str, bool]]) -> dict:
    """The run's config (`start_or_resume`): `given` names, per setting, the option that set it and
    whether it was given, so a resume refuses a given value that differs from the run's."""
    values = {key: (option, fresh[key] if was_given else None) for key, (option, was_given) in given.items()}
    return start_or_resume(
        run_dir, resume, fresh, ("data_fingerprints", "views", "preset"), "data, --views or --preset", values
    )


def _run_settings(
    preset: Preset, views: int, seed: int, data: list[Path], fingerprints: list[dict], vit_weights: Path | None
) -> dict:
    return {
        "preset": preset.name,
        "views": views,
        "seed": seed,
        "data": [str(p) for p in data],
        "data_fingerprints": fingerprints,
        "train": asdict(preset.nerf_train),
        "nerf": preset.nerf.to_dict(),
        "vit_weights": str(vit_weights) if vit_weights else None,
    }


def _loop_config(cfg: TrainConfig, total: int, per_epoch: int, checkpoint_every: int) -> LoopConfig:
    rays = cfg.rays_per_sample * cfg.batch_size
    return LoopConfig(
        total,
        per_epoch,
        cfg.log_every,
        checkpoint_every,
        "train-nerf",
        postfix=(("loss", ".4f"), ("psnr_fine", ".1f")),
        summarise=lambda w: _rays_per_second(w, rays),
    )


def _first_view(model: MVNeRF, data: Path, views: int) -> dict:
    """The first training scene's view 0 rendered from its first `views` views (itself included):
    render | depth | truth, the picture TensorBoard shows at each checkpoint."""
    from shared.dataset import DatasetReader
    from shared.nerf.data import view_tensors
    from shared.nerf.evaluate import render_view, side_by_side

    device = next(model.parameters()).device
    reader = DatasetReader(data)
    try:
        scene = reader.scene(0, views=list(range(views)))
    finally:
        reader.close()
    t = {k: v.to(device) for k, v in view_tensors(scene.views).items()}
    was_training = model.training
    model.eval()  # batch norm's running statistics stay the training's
    with torch.no_grad():
        sources = model.encode(t["images"][None], t["K"][None], t["camera_from_world"][None])
        h, w = scene.views[0].rgb.shape[:2]
        rgb, depth = render_view(model, sources, t["K"][0], t["world_from_camera"][0], h, w)
    model.train(was_training)
    s = model.cfg.sampling
    return {"render/first_view": side_by_side(rgb, depth, scene.views[0].rgb / 255.0, s.near, s.far)}


def _rays_per_second(window: list[dict], rays_per_step: int) -> dict[str, float]:
    seconds = sum(s["data_seconds"] + s["compute_seconds"] for s in window)
    return {"rays_per_second": rays_per_step * len(window) / max(1e-9, seconds)}
