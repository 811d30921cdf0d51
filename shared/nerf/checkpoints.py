"""Saving and loading mVNeRF backbones (safetensors + JSON sidecar)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from shared.base.errors import UserError
from shared.config.nerf import NerfConfig
from shared.engine.checkpoint import load_checkpoint, save_checkpoint
from shared.nerf.model import MVNeRF

KIND = "mvnerf"


def save_backbone(stem: Path, model: MVNeRF, sidecar: dict[str, Any]) -> Path:
    return save_checkpoint(stem, model.state_dict(), {**sidecar, "kind": KIND, "nerf": model.cfg.to_dict()})


def load_backbone(path: Path, device: torch.device | str = "cpu") -> tuple[MVNeRF, dict[str, Any]]:
    """The backbone a checkpoint describes, weights loaded exactly; UserError if it is not one."""
    tensors, sidecar = load_checkpoint(path)
    if sidecar.get("kind") != KIND:
        raise UserError(f"{path} is not an mVNeRF checkpoint (kind {sidecar.get('kind')!r})")
    try:
        model = MVNeRF(NerfConfig.from_dict(sidecar["nerf"]))
        model.load_state_dict(tensors, strict=True)
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise UserError(
            f"{path}: weights do not match the configuration in its sidecar ({str(e).splitlines()[0]})"
        ) from None
    return model.to(device), sidecar
