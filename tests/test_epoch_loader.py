"""The one DataLoader that serves every epoch (`shared.engine.training.EpochLoader`): its worker processes
start once, and what it yields equals what a fresh single-process pass of each epoch yields."""

from __future__ import annotations

import os

import numpy as np
import torch

from shared.engine.training import EpochLoader, epoch_batches


class Draws:
    """Item k in epoch e: (e, k, a draw from (seed, e, k), the pid that made it)."""

    def __init__(self, items: int, seed: int):
        self.items, self.seed, self.epoch = items, seed, 0

    def __len__(self) -> int:
        return self.items

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        draw = np.random.default_rng([self.seed, self.epoch, k]).random()
        return {
            "epoch": torch.tensor(self.epoch),
            "k": torch.tensor(k),
            "draw": torch.tensor(draw, dtype=torch.float64),
            "pid": torch.tensor(os.getpid()),
        }


def expected(items: int, batch: int, seed: int, epoch: int, start: int = 0) -> list[list[tuple[int, int, float]]]:
    out = []
    for ks in epoch_batches(items, batch, seed, epoch, drop_last=False)[start:]:
        out.append([(epoch, k, float(np.random.default_rng([seed, epoch, k]).random())) for k in ks])
    return out


def drawn(batches) -> list[list[tuple[int, int, float]]]:
    return [
        [(int(e), int(k), float(d)) for e, k, d in zip(b["epoch"], b["k"], b["draw"], strict=True)] for b in batches
    ]


def test_workers_see_each_epoch_and_stay_alive():
    data = Draws(items=10, seed=3)
    loader = EpochLoader(data, batch_size=3, workers=1, seed=3)
    pids = set()
    for epoch in range(3):
        batches = list(loader.epoch(epoch))
        assert drawn(batches) == expected(10, 3, 3, epoch)
        pids |= {int(p) for b in batches for p in b["pid"]}
    assert len(pids) == 1 and os.getpid() not in pids  # one worker process served all three epochs


def test_a_pass_left_early_does_not_leak_into_the_next():
    data = Draws(items=12, seed=5)
    loader = EpochLoader(data, batch_size=2, workers=1, seed=5)
    for batch in loader.epoch(0):
        break  # the worker had prefetched more of epoch 0
    assert drawn(loader.epoch(1)) == expected(12, 2, 5, 1)
    assert drawn(loader.epoch(4, start_batch=2)) == expected(12, 2, 5, 4, start=2)


def test_in_process_equals_workers():
    a = EpochLoader(Draws(9, 1), batch_size=4, workers=0, seed=1)
    b = EpochLoader(Draws(9, 1), batch_size=4, workers=2, seed=1)
    for epoch in (0, 7):
        assert drawn(a.epoch(epoch)) == drawn(b.epoch(epoch)) == expected(9, 4, 1, epoch)
