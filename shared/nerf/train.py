"""One optimisation step and one epoch of mVNeRF training (what `pool` and every federated
client run); no files, no Flower: callers own checkpoints and logging."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from shared.config.nerf import TrainConfig
from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.rays import pixel_rays
from shared.nerf.schedule import lr_factor


def make_optimizer(model: MVNeRF, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam with the visual embedding at lr_encoder and both fields at lr_field."""
    encoder = list(model.encoder.parameters())
    ids = {id(p) for p in encoder}
    fields = [p for p in model.parameters() if id(p) not in ids]
    return torch.optim.Adam([
        {"params": encoder, "lr": cfg.lr_encoder, "base_lr": cfg.lr_encoder, "name": "encoder"},
        {"params": fields, "lr": cfg.lr_field, "base_lr": cfg.lr_field, "name": "field"},
    ])


def set_learning_rates(optimizer: torch.optim.Optimizer, factor: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor


def step_generator(seed: int, step: int, device: torch.device) -> torch.Generator:
    """The random stream of one step (rays, sample jitter): a function of (seed, step) only."""
    return torch.Generator(device=device).manual_seed(seed * 1_000_003 + step)


def sample_target_rays(batch: dict, rays: int, generator: torch.Generator):
    """Random pixels of each target image: ray origins, directions (B, R, 3) and their colours."""
    image = batch["tgt_image"]
    B, _, H, W = image.shape
    idx = torch.randint(H * W, (B, rays), generator=generator, device=image.device)
    uv = torch.stack([idx % W, idx // W], -1).float()
    origins, dirs = pixel_rays(batch["tgt_K"], batch["tgt_world_from_camera"], uv)
    colours = torch.gather(image.flatten(2), 2, idx[:, None].expand(B, 3, rays)).transpose(1, 2)
    return origins, dirs, colours


def training_step(model: MVNeRF, optimizer: torch.optim.Optimizer, batch: dict, cfg: TrainConfig,
                  generator: torch.Generator) -> dict[str, float]:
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
    return {"loss": loss.item(), "mse_coarse": mse_coarse.item(), "mse_fine": mse_fine.item(),
            "psnr_fine": -10.0 * math.log10(max(mse_fine.item(), 1e-10)), "grad_norm": float(grad_norm)}


def steps_per_epoch(dataset: ViewSampleDataset, batch_size: int) -> int:
    return math.ceil(len(dataset) / batch_size)


def epoch_loader(dataset: ViewSampleDataset, cfg: TrainConfig, seed: int, epoch: int, start_batch: int = 0) -> DataLoader:
    """The epoch's batches in a (seed, epoch)-determined order, from batch `start_batch` on."""
    dataset.epoch = epoch
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed * 100_003 + epoch)).tolist()
    batches = [order[i:i + cfg.batch_size] for i in range(0, len(order), cfg.batch_size)][start_batch:]
    return DataLoader(dataset, batch_sampler=batches, num_workers=cfg.workers, persistent_workers=False)


@dataclass
class EpochResult:
    steps: int
    examples: int  # samples (scenes) seen
    loss: float  # mean over the epoch's steps
    data_seconds: float  # waiting for the loader
    compute_seconds: float


def train_epoch(model: MVNeRF, optimizer: torch.optim.Optimizer, dataset: ViewSampleDataset, cfg: TrainConfig, *,
                epoch: int, global_step: int, total_steps: int, seed: int, device: torch.device,
                start_batch: int = 0, max_steps: int | None = None,
                on_step: Callable[[int, dict[str, float]], None] | None = None) -> EpochResult:
    """Train over one epoch of `dataset` (or until `max_steps` steps); learning rates follow the
    run's schedule at `global_step` of `total_steps`. `on_step(step_after, stats)` sees each step."""
    steps = examples = 0
    loss_sum = data_s = compute_s = 0.0
    tick = time.perf_counter()
    for batch in epoch_loader(dataset, cfg, seed, epoch, start_batch):
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        loaded = time.perf_counter()
        factor = lr_factor(global_step, total_steps, cfg)
        set_learning_rates(optimizer, factor)
        stats = training_step(model, optimizer, batch, cfg, step_generator(seed, global_step, device))
        done = time.perf_counter()
        step_data, step_compute = loaded - tick, done - loaded
        data_s, compute_s = data_s + step_data, compute_s + step_compute
        tick = done
        global_step += 1
        steps += 1
        examples += batch["tgt_image"].shape[0]
        loss_sum += stats["loss"]
        if on_step is not None:
            on_step(global_step, {**stats, "lr_factor": factor, "data_seconds": step_data, "compute_seconds": step_compute})
        if max_steps is not None and steps >= max_steps:
            break
    return EpochResult(steps, examples, loss_sum / max(steps, 1), data_s, compute_s)
