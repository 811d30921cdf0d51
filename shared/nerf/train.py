"""One optimisation step and one epoch of mVNeRF training (what `pool` and every federated
client run); no files, no Flower: the run loop (shared.engine.training) or the ClientApp owns the rest."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F

from shared.config.nerf import TrainConfig
from shared.engine.training import EpochLoader, EpochResult, StepFn, run_epoch, step_generator, steps_per_epoch
from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.rays import pixel_rays
from shared.nerf.schedule import Schedule


def make_optimizer(model: MVNeRF, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam with the visual embedding at lr_encoder and both fields at lr_field."""
    encoder = list(model.encoder.parameters())
    ids = {id(p) for p in encoder}
    fields = [p for p in model.parameters() if id(p) not in ids]
    return torch.optim.Adam(
        [
            {"params": encoder, "lr": cfg.lr_encoder, "base_lr": cfg.lr_encoder, "name": "encoder"},
            {"params": fields, "lr": cfg.lr_field, "base_lr": cfg.lr_field, "name": "field"},
        ]
    )


def set_learning_rates(optimizer: torch.optim.Optimizer, factor: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor


def sample_target_rays(batch: dict, rays: int, generator: torch.Generator):
    """Random pixels of each target image: ray origins, directions (B, R, 3) and their colours."""
    image = batch["tgt_image"]
    B, _, H, W = image.shape
    idx = torch.randint(H * W, (B, rays), generator=generator, device=image.device)
    uv = torch.stack([idx % W, idx // W], -1).float()
    origins, dirs = pixel_rays(batch["tgt_K"], batch["tgt_world_from_camera"], uv)
    colours = torch.gather(image.flatten(2), 2, idx[:, None].expand(B, 3, rays)).transpose(1, 2)
    return origins, dirs, colours


def training_step(
    model: MVNeRF, optimizer: torch.optim.Optimizer, batch: dict, cfg: TrainConfig, generator: torch.Generator
) -> dict[str, float]:
    """Loss = coarse MSE + fine MSE on random rays of the target view; gradient clipping."""
    model.train()
    sources = model.encode(batch["src_images"], batch["src_K"], batch["src_camera_from_world"])
    origins, dirs, target = sample_target_rays(batch, cfg.rays_per_sample, generator)
    out = model.render_rays(sources, origins, dirs, perturb=True, generator=generator)
    mse_coarse = F.mse_loss(out.coarse.rgb, target)
    mse_fine = F.mse_loss(out.fine.rgb, target)
    loss = mse_coarse + mse_fine
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    return {
        "loss": loss.item(),
        "mse_coarse": mse_coarse.item(),
        "mse_fine": mse_fine.item(),
        "psnr_fine": -10.0 * math.log10(max(mse_fine.item(), 1e-10)),
        "grad_norm": float(grad_norm),
    }


def step_function(
    model: MVNeRF,
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    *,
    seed: int,
    total_steps: int,
    device: torch.device,
    schedule: Schedule | None = None,
) -> StepFn:
    """One step of the run's schedule (`schedule`, default the plain one of `total_steps`): learning
    rates at the step's place in it, then `training_step` on the step's own random stream."""
    schedule = schedule or Schedule.plain(total_steps)

    def step(batch: dict, global_step: int) -> dict[str, float]:
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        factor = schedule.factor(global_step, cfg)
        set_learning_rates(optimizer, factor)
        stats = training_step(model, optimizer, batch, cfg, step_generator(seed, global_step, device))
        return {**stats, "lr_factor": factor}

    return step


def epoch_steps(dataset: ViewSampleDataset, cfg: TrainConfig) -> int:
    return steps_per_epoch(len(dataset), cfg.batch_size, drop_last=False)


def epoch_loader(dataset: ViewSampleDataset, cfg: TrainConfig, seed: int) -> EpochLoader:
    """The loader of every epoch of `dataset` (keep it: its worker processes outlive an epoch)."""
    return EpochLoader(dataset, cfg.batch_size, cfg.workers, seed)


def train_epoch(
    model: MVNeRF,
    optimizer: torch.optim.Optimizer,
    loader: EpochLoader,
    cfg: TrainConfig,
    *,
    epoch: int,
    global_step: int,
    total_steps: int,
    seed: int,
    device: torch.device,
    max_steps: int | None = None,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    schedule: Schedule | None = None,
) -> EpochResult:
    """One epoch of `loader`'s dataset (what a federated site trains per round), or its first
    `max_steps`; learning rates follow the run's schedule (`schedule`, default the plain one of
    `total_steps`) at `global_step`."""
    step = step_function(model, optimizer, cfg, seed=seed, total_steps=total_steps, device=device, schedule=schedule)
    return run_epoch(loader.epoch(epoch), step, global_step, max_steps, on_step)
