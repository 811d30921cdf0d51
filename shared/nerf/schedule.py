"""The thesis's learning-rate schedule (table 3.1) as fractions of the run."""

from __future__ import annotations

from shared.config.nerf import TrainConfig


def lr_factor(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """Multiplier on the base rates at `step` (0-based) of `total_steps`.

    Linear warm-up over the first warmup_fraction, hold, then finetune_factor from
    finetune_fraction on (paper: 10k / 450k / 500k steps -> 0.02 / 0.9, rates / 10).
    """
    progress = step / max(total_steps, 1)
    if progress < cfg.warmup_fraction:
        return (step + 1) / max(1.0, cfg.warmup_fraction * total_steps)
    if progress >= cfg.finetune_fraction:
        return cfg.finetune_factor
    return 1.0
