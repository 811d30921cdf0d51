"""Grasp-training samples: per scene, the camera measurements and one demonstration of that scene.

Item k is the k-th scene (over all files) that holds at least one demonstration. Each epoch
draws afresh, from (seed, epoch, k) only, which source views and which demonstration the item
uses and which window of the demonstration's trajectory the trajectory loss sees, so a resumed
run and any number of DataLoader workers see the same samples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from shared.dataset import DatasetReader
from shared.errors import UserError
from shared.nerf.data import view_tensors

WINDOW = 6  # consecutive demonstration poses per trajectory-loss window (thesis 4.2.1)


def trajectory_window(trajectory: np.ndarray, start: int, length: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Poses a_t (length, 7) and their successors a_{t+1} (length, 7) from sample `start` on.

    Past the last sample the final pose is repeated (the demonstration holds its grasp)."""
    idx = np.minimum(np.arange(start, start + length + 1), len(trajectory) - 1)
    poses = trajectory[idx]
    return poses[:-1], poses[1:]


class GraspSampleDataset(Dataset):
    def __init__(self, paths: list[Path], num_views: int, seed: int = 0):
        if not paths:
            raise UserError("no dataset files given (--data)")
        self.readers = [DatasetReader(p) for p in paths]
        for r in self.readers:
            if r.info["views_per_scene"] < num_views:
                raise UserError(f"{r.path} has {r.info['views_per_scene']} views per scene; {num_views} needed")
        self.items = [
            (k, i, len(rec.get("demos", [])))
            for k, r in enumerate(self.readers)
            for i, rec in enumerate(r.records())
            if rec.get("demos")
        ]
        if not self.items:
            raise UserError(
                f"no demonstrations in {', '.join(str(p) for p in paths)}; render the data without --no-demos"
            )
        self.num_views, self.seed, self.epoch = num_views, seed, 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        r, i, demos = self.items[k]
        reader = self.readers[r]
        rng = np.random.default_rng([self.seed, self.epoch, k])
        chosen = rng.choice(reader.info["views_per_scene"], size=self.num_views, replace=False).tolist()
        scene = reader.scene(i, views=chosen)
        by_index = dict(zip(sorted(chosen), scene.views))
        views = view_tensors([by_index[v] for v in chosen])
        demo = scene.demos[int(rng.integers(demos))]
        start = int(rng.integers(max(1, len(demo.trajectory) - 1)))
        current, following = trajectory_window(demo.trajectory, start)
        return {
            "images": views["images"],
            "K": views["K"],
            "camera_from_world": views["camera_from_world"],
            "grasp": torch.tensor(demo.grasp.as_array(), dtype=torch.float32),
            "window": torch.tensor(current, dtype=torch.float32),
            "window_next": torch.tensor(following, dtype=torch.float32),
        }
