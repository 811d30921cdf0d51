"""The thesis's learning-rate schedule (table 3.1) as fractions of the run, and the same schedule
with its warm-up and its drop placed as in runs of other lengths (budgets branched from one trunk).

A plain run of T steps warms up over warmup_fraction * T, holds, and drops by finetune_factor from
finetune_fraction * T on. `Schedule(warmup_total, decay_total)` warms up as a run of `warmup_total`
steps does and drops where a run of `decay_total` does (never when it is None): a *trunk* that
budgets branch from is `Schedule(W, None)`, and the branch of budget T is `Schedule(W, T)`, equal
to the trunk up to its drop. With W = T that is the plain run of T steps, bit for bit
(`Schedule.plain`, `lr_factor`); `shared.studies.budgets` builds the branches.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.config.nerf import TrainConfig


@dataclass(frozen=True)
class Schedule:
    warmup_total: int  # the warm-up is that of a plain run of this many steps
    decay_total: int | None  # the drop is where a plain run of this many steps has it; None: never

    @staticmethod
    def plain(total_steps: int) -> Schedule:
        return Schedule(total_steps, total_steps)

    def factor(self, step: int, cfg: TrainConfig) -> float:
        """Multiplier on the base rates at `step` (0-based)."""
        if step / max(self.warmup_total, 1) < cfg.warmup_fraction:
            return (step + 1) / max(1.0, cfg.warmup_fraction * self.warmup_total)
        if self.decay_total is not None and step / max(self.decay_total, 1) >= cfg.finetune_fraction:
            return cfg.finetune_factor
        return 1.0

    def to_dict(self) -> dict[str, int | None]:
        return {"warmup_total": self.warmup_total, "decay_total": self.decay_total}

    @staticmethod
    def from_dict(d: dict) -> Schedule:
        decay = d.get("decay_total")
        return Schedule(int(d["warmup_total"]), None if decay is None else int(decay))


@dataclass(frozen=True)
class EpochSchedule:
    """A `Schedule` in epochs (a federation's rounds: one local epoch each), for runs whose steps
    per epoch are known only once their data is open."""

    warmup_epochs: int
    decay_epochs: int | None  # None: never (a trunk)

    def in_steps(self, per_epoch: int) -> Schedule:
        decay = None if self.decay_epochs is None else self.decay_epochs * per_epoch
        return Schedule(self.warmup_epochs * per_epoch, decay)


def lr_factor(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """Multiplier on the base rates at `step` (0-based) of a plain run of `total_steps`.

    Linear warm-up over the first warmup_fraction, hold, then finetune_factor from
    finetune_fraction on (paper: 10k / 450k / 500k steps -> 0.02 / 0.9, rates / 10).
    """
    return Schedule.plain(total_steps).factor(step, cfg)
