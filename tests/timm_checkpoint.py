"""Small ViT checkpoints in timm's format (key names, shapes, a classifier head), written by tests
where no pretrained weights can exist on the machine."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import save_file

from shared.config.nerf import ViTConfig


def timm_state(cfg: ViTConfig, seed: int = 0, grid: int | None = None, classes: int = 10) -> dict[str, torch.Tensor]:
    """A random state dict with timm's ViT key names and shapes (plus the classifier head)."""
    gen = torch.Generator().manual_seed(seed)
    d, p, h = cfg.dim, cfg.patch_size, int(cfg.dim * cfg.mlp_ratio)
    g = cfg.grid if grid is None else grid

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen) * 0.1

    state = {
        "cls_token": r(1, 1, d),
        "pos_embed": r(1, 1 + g * g, d),
        "patch_embed.proj.weight": r(d, 3, p, p),
        "patch_embed.proj.bias": r(d),
        "norm.weight": 1 + r(d),
        "norm.bias": r(d),
        "head.weight": r(classes, d),
        "head.bias": r(classes),
    }
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        state.update(
            {
                b + "norm1.weight": 1 + r(d),
                b + "norm1.bias": r(d),
                b + "attn.qkv.weight": r(3 * d, d),
                b + "attn.qkv.bias": r(3 * d),
                b + "attn.proj.weight": r(d, d),
                b + "attn.proj.bias": r(d),
                b + "norm2.weight": 1 + r(d),
                b + "norm2.bias": r(d),
                b + "mlp.fc1.weight": r(h, d),
                b + "mlp.fc1.bias": r(h),
                b + "mlp.fc2.weight": r(d, h),
                b + "mlp.fc2.bias": r(d),
            }
        )
    return state


def save(state: dict[str, torch.Tensor], path: Path) -> Path:
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    return path


def write_timm_checkpoint(path: Path, preset: str = "tiny", seed: int = 0) -> Path:
    """A random timm-format checkpoint that fits `preset`'s ViT."""
    from shared.config.presets import get_preset

    return save(timm_state(get_preset(preset).nerf.encoder.vit, seed), path)
