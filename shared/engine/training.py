"""The one training loop of every run directory (backbone and grasp runs alike).

What the loop owns: the epoch's batch order (a function of seed and epoch only), each step's
random stream (a function of seed and step only), resuming from the newest checkpoint with its
optimiser state, `metrics.jsonl` lines averaged over each logging window, periodic checkpoints
and the progress bar. What it does not know: the model, its loss and its files; the caller
passes one step (`StepFn`) and how to save and load itself (`Checkpointer`).

Epochs: step s (1-based) belongs to epoch (s - 1) // steps_per_epoch (0-based); a metrics line
carries the epoch of its last step. A run resumed at step s continues at batch s mod
steps_per_epoch of epoch s // steps_per_epoch, so a resumed run draws what an uninterrupted one
would.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from shared.base.errors import UserError
from shared.engine.checkpoint import load_checkpoint, save_checkpoint
from shared.engine.events import EventLog
from shared.engine.rundir import latest_checkpoint, truncate_metrics

log = logging.getLogger(__name__)


# --- randomness --------------------------------------------------------------------------------


def step_generator(seed: int, step: int, device: torch.device | str) -> torch.Generator:
    """The random stream of one step (rays, negatives, jitter): a function of (seed, step) only."""
    return torch.Generator(device=device).manual_seed(seed * 1_000_003 + step)


def steps_per_epoch(items: int, batch_size: int, drop_last: bool) -> int:
    """Batches in an epoch of `items`; with `drop_last` a final partial batch is left out."""
    return max(1, items // batch_size) if drop_last else math.ceil(items / batch_size)


def epoch_batches(items: int, batch_size: int, seed: int, epoch: int, drop_last: bool) -> list[list[int]]:
    """The epoch's batches of item indices, in a (seed, epoch)-determined order."""
    order = torch.randperm(items, generator=torch.Generator().manual_seed(seed * 100_003 + epoch)).tolist()
    return [order[i * batch_size : (i + 1) * batch_size] for i in range(steps_per_epoch(items, batch_size, drop_last))]


class EpochDataset(Protocol):
    epoch: int  # what the dataset draws per item (views, demonstration) depends on it

    def __len__(self) -> int: ...


class _EpochItem(Dataset):
    """`dataset` indexed by (epoch, k): a worker's copy learns the epoch from each index it gets."""

    def __init__(self, dataset: EpochDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        self.dataset.epoch = key[0]
        return self.dataset[key[1]]  # type: ignore[index]


class _Batches:
    """The batch sampler of an `EpochLoader`: whatever epoch it was last set to."""

    def __init__(self) -> None:
        self.batches: list[list[tuple[int, int]]] = []

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class EpochLoader:
    """One DataLoader for every epoch of `dataset`: its worker processes start once and stay
    (`persistent_workers`), each epoch only sets which batches the next pass draws. The items are
    those of a fresh DataLoader per epoch: the epoch travels with each index to the workers."""

    def __init__(self, dataset: EpochDataset, batch_size: int, workers: int, seed: int, *, drop_last: bool = False):
        self.dataset, self.batch_size, self.seed, self.drop_last = dataset, batch_size, seed, drop_last
        self._batches = _Batches()
        self._loader = DataLoader(
            _EpochItem(dataset), batch_sampler=self._batches, num_workers=workers, persistent_workers=workers > 0
        )

    def epoch(self, epoch: int, start_batch: int = 0) -> DataLoader:
        """The epoch's batches from batch `start_batch` on (the dataset is told which epoch it is)."""
        self.dataset.epoch = epoch
        order = epoch_batches(len(self.dataset), self.batch_size, self.seed, epoch, self.drop_last)[start_batch:]
        self._batches.batches = [[(epoch, k) for k in batch] for batch in order]
        return self._loader


# --- optimiser state ---------------------------------------------------------------------------


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """Adam's per-parameter state as flat named tensors ("<param index>.<name>")."""
    out = {}
    for idx, state in optimizer.state_dict()["state"].items():
        for name, value in state.items():
            out[f"{idx}.{name}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return out


def restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    current = optimizer.state_dict()
    try:
        optimizer.load_state_dict({"state": state, "param_groups": current["param_groups"]})
    except (ValueError, RuntimeError) as e:
        raise UserError(f"optimizer state does not match the model ({e})") from None


def save_optimizer(stem: Path, optimizer: torch.optim.Optimizer, step: int) -> None:
    save_checkpoint(Path(f"{stem}.optimizer"), optimizer_tensors(optimizer), {"kind": "adam-state", "step": step})


def restore_optimizer_of(model_checkpoint: Path, optimizer: torch.optim.Optimizer) -> None:
    """Load the optimiser state saved beside `model_checkpoint` (by `save_optimizer`)."""
    tensors, _ = load_checkpoint(Path(f"{model_checkpoint.with_suffix('')}.optimizer.safetensors"))
    restore_optimizer(optimizer, tensors)


# --- the loop ----------------------------------------------------------------------------------


class Checkpointer(Protocol):
    def save(self, stem: Path, step: int) -> Path:
        """Write the model at `step` as `stem.safetensors` (+ sidecar); returns the tensor file."""
        ...

    def load(self, path: Path) -> dict[str, Any]:
        """Load the weights of checkpoint `path` into the model; returns its sidecar."""
        ...


StepFn = Callable[[dict[str, Any], int], dict[str, float]]
"""step_fn(batch, step) -> the step's statistics; `step` is 0-based (the steps done before it)."""


@dataclass
class EpochResult:
    steps: int
    examples: int  # items (scenes) seen
    loss: float  # mean over the epoch's steps
    data_seconds: float  # waiting for the loader
    compute_seconds: float  # in step_fn


def run_epoch(
    loader: DataLoader,
    step_fn: StepFn,
    first_step: int,
    max_steps: int | None = None,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> EpochResult:
    """The steps of one epoch's `loader` (or its first `max_steps`); `on_step(steps_done, stats)`
    sees each step's statistics with its `data_seconds` and `compute_seconds`."""
    steps = examples = 0
    loss_sum = data_s = compute_s = 0.0
    tick = time.perf_counter()
    for batch in loader:
        loaded = time.perf_counter()
        stats = step_fn(batch, first_step + steps)
        done = time.perf_counter()
        step_data, step_compute = loaded - tick, done - loaded
        data_s, compute_s, tick = data_s + step_data, compute_s + step_compute, done
        steps += 1
        examples += len(next(iter(batch.values())))
        loss_sum += stats["loss"]
        if on_step is not None:
            on_step(first_step + steps, {**stats, "data_seconds": step_data, "compute_seconds": step_compute})
        if max_steps is not None and steps >= max_steps:
            break
    return EpochResult(steps, examples, loss_sum / max(steps, 1), data_s, compute_s)


@dataclass(frozen=True)
class LoopConfig:
    total_steps: int
    steps_per_epoch: int
    log_every: int
    checkpoint_every: int
    desc: str  # the progress bar's label
    postfix: tuple[tuple[str, str], ...] = (("loss", ".4f"),)  # (statistic, format) shown on the bar
    summarise: Callable[[list[dict[str, float]]], dict[str, float]] | None = None  # extra metrics per window
    pictures: Callable[[], dict[str, Any]] | None = None  # TensorBoard images (tag -> HxWx3 uint8) at checkpoints


class TrainingRun:
    """A run directory's training: resume, then epochs of steps until `total_steps`."""

    def __init__(self, run_dir: Path, cfg: LoopConfig, optimizer: torch.optim.Optimizer, checkpointer: Checkpointer):
        self.run_dir, self.cfg, self.optimizer, self.checkpointer = run_dir, cfg, optimizer, checkpointer
        self.step = 0

    def resume(self) -> int:
        """Continue from the newest checkpoint (weights, optimiser, metrics up to its step)."""
        latest = latest_checkpoint(self.run_dir)
        if latest is not None:
            sidecar = self.checkpointer.load(latest)
            restore_optimizer_of(latest, self.optimizer)
            self.step = int(sidecar["step"])
            log.info("resuming %s at step %d of %d", self.run_dir, self.step, self.cfg.total_steps)
        truncate_metrics(self.run_dir / "metrics.jsonl", self.step)
        return self.step

    def checkpoint(self, at: int) -> Path:
        stem = self.run_dir / "checkpoints" / f"step-{at:07d}"
        save_optimizer(stem, self.optimizer, at)
        path = self.checkpointer.save(stem, at)
        events = getattr(self, "events", None)
        if self.cfg.pictures is not None and events is not None:
            with torch.random.fork_rng():  # a picture draws no random number the training would have drawn
                for tag, image in self.cfg.pictures().items():
                    events.image(tag, at, image)
        return path

    def run(self, loader: Callable[[int, int], DataLoader], step_fn: StepFn) -> int:
        """Train to the end: `loader(epoch, start_batch)` gives an epoch's batches from a batch on.
        Returns the step reached (= total_steps); the last checkpoint is written at it."""
        cfg = self.cfg
        window: list[dict[str, float]] = []
        bar = tqdm(total=cfg.total_steps, initial=self.step, desc=cfg.desc, unit="step", disable=None)
        self.events = EventLog(self.run_dir, resumed_at=self.step)  # beside metrics.jsonl, from its lines
        try:
            with open(self.run_dir / "metrics.jsonl", "a") as metrics:

                def on_step(at: int, stats: dict[str, float]) -> None:
                    window.append(stats)
                    bar.update(1)
                    self._after_step(at, window, metrics, bar)

                while self.step < cfg.total_steps:
                    epoch, start_batch = divmod(self.step, cfg.steps_per_epoch)
                    done = run_epoch(
                        loader(epoch, start_batch), step_fn, self.step, cfg.total_steps - self.step, on_step
                    )
                    self.step += done.steps
            self.checkpoint(self.step)
        finally:
            bar.close()
            self.events.close()
        return self.step

    def _after_step(self, at: int, window: list[dict[str, float]], metrics: Any, bar: tqdm) -> None:
        cfg = self.cfg
        if at % cfg.log_every == 0 or at == cfg.total_steps:
            line: dict[str, Any] = {
                "step": at,
                "epoch": (at - 1) // cfg.steps_per_epoch,
                **{k: sum(s[k] for s in window) / len(window) for k in window[0]},
            }
            if cfg.summarise is not None:
                line.update(cfg.summarise(window))
            metrics.write(json.dumps(line) + "\n")
            metrics.flush()
            self.events.scalars(at, line, prefix="train/", skip=("step",))
            for i, group in enumerate(self.optimizer.param_groups):
                self.events.scalars(at, {f"lr/group{i}": float(group["lr"])})
            bar.set_postfix({k: format(line[k], f) for k, f in cfg.postfix})
            window.clear()
        if at % cfg.checkpoint_every == 0 and at < cfg.total_steps:
            self.checkpoint(at)
            self.events.flush()
