"""Checkpoints: safetensors tensors plus a JSON sidecar, both written atomically.

`NAME.safetensors` holds the tensors, `NAME.json` the sidecar (config, step or round, data
fingerprints, versions). Each is written to a temporary name and renamed, the sidecar last, so
a sidecar always describes a complete tensor file.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from shared.base.errors import UserError
from shared.base.files import atomic_path, atomic_write_json


def versions() -> dict[str, str]:
    return {"python": platform.python_version(), "torch": torch.__version__}


def save_checkpoint(stem: Path, tensors: dict[str, torch.Tensor], sidecar: dict[str, Any]) -> Path:
    """Write `stem.safetensors` and `stem.json`; returns the tensor file's path."""
    stem = Path(stem)
    path = stem.with_name(stem.name + ".safetensors")
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))
    atomic_write_json(stem.with_name(stem.name + ".json"), {**sidecar, "versions": versions()})
    return path


def load_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Tensors and sidecar of a checkpoint (path to the .safetensors or the stem)."""
    path = Path(path)
    path = path if path.suffix == ".safetensors" else path.with_name(path.name + ".safetensors")
    sidecar_path = path.with_suffix(".json")
    if not path.is_file():
        raise UserError(f"checkpoint not found: {path}")
    try:
        tensors = load_file(path)
    except (SafetensorError, OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable safetensors checkpoint ({e})".splitlines()[0]) from None
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except FileNotFoundError:
        raise UserError(f"checkpoint sidecar missing: {sidecar_path}") from None
    except json.JSONDecodeError as e:
        raise UserError(f"checkpoint sidecar {sidecar_path} is not valid JSON ({e})") from None
    return tensors, sidecar
