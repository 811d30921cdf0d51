"""Building a backbone: a freshly initialised mVNeRF, optionally with pretrained ViT weights, and
the device models run on."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from shared.base.errors import UserError
from shared.config.presets import Preset
from shared.nerf.model import MVNeRF
from shared.nerf.vit import load_timm_weights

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


def check_vit_weights(preset: Preset, path: Path) -> None:
    """Fail now, with one line, if `path` cannot initialise the preset's ViT (before a run starts)."""
    if not path.is_file():
        raise UserError(f"--vit-weights: file not found: {path}")
    build_model(preset, path)
