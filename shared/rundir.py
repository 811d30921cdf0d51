"""What every training run directory shares (backbone and grasp runs alike): the resolved
`config.json`, checkpoints with their optimiser state, and `metrics.jsonl`, with resume."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from shared.checkpoint import load_checkpoint, save_checkpoint
from shared.errors import UserError
from shared.files import atomic_write_bytes, atomic_write_json
from shared.nerf.checkpoints import optimizer_tensors, restore_optimizer


def start_or_resume(run_dir: Path, resume: bool, fresh: dict[str, Any], must_match: tuple[str, ...],
                    what: str) -> dict[str, Any]:
    """The run's config: on resume the stored one (its `must_match` entries must equal `fresh`'s;
    `what` names them for the user), otherwise `fresh`, written to a new run directory."""
    path = run_dir / "config.json"
    if resume:
        if not path.is_file():
            raise UserError(f"--resume: {run_dir} holds no run (no config.json)")
        config = json.loads(path.read_text())
        if any(config.get(k) != fresh[k] for k in must_match):
            raise UserError(f"--resume: {what} differ from the run in {run_dir}")
        return config
    if path.exists():
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it or choose a new --run-dir")
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, fresh)
    return fresh


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint whose sidecar exists (the sidecar is written last)."""
    sidecars = sorted((run_dir / "checkpoints").glob("step-*[0-9].json"))
    return sidecars[-1].with_suffix(".safetensors") if sidecars else None


def truncate_metrics(path: Path, step: int) -> None:
    """Drop the metrics lines after `step` (they belong to steps a resume repeats)."""
    if path.exists():
        keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
        atomic_write_bytes(path, ("\n".join(keep) + "\n").encode() if keep else b"")


def save_optimizer(stem: Path, optimizer: torch.optim.Optimizer, step: int) -> None:
    save_checkpoint(Path(f"{stem}.optimizer"), optimizer_tensors(optimizer), {"kind": "adam-state", "step": step})


def restore_optimizer_of(model_checkpoint: Path, optimizer: torch.optim.Optimizer) -> None:
    """Load the optimiser state saved beside `model_checkpoint` (by `save_optimizer`)."""
    tensors, _ = load_checkpoint(Path(f"{model_checkpoint.with_suffix('')}.optimizer.safetensors"))
    restore_optimizer(optimizer, tensors)
