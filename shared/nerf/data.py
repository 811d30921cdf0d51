"""Training samples for the NeRF: per scene, one target view and V source views of that scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from shared.base.errors import UserError
from shared.dataset import CameraView, DatasetReader


def view_tensors(views: list[CameraView]) -> dict[str, torch.Tensor]:
    """Images (V, 3, H, W) in [0, 1], intrinsics (V, 3, 3), camera_from_world (V, 4, 4)."""
    return {
        "images": torch.from_numpy(np.stack([v.rgb for v in views])).permute(0, 3, 1, 2).float() / 255.0,
        "K": torch.tensor(np.stack([v.intrinsics.K for v in views]), dtype=torch.float32),
        "camera_from_world": torch.tensor(
            np.stack([v.world_from_camera.inverse().matrix() for v in views]), dtype=torch.float32
        ),
        "world_from_camera": torch.tensor(np.stack([v.world_from_camera.matrix() for v in views]), dtype=torch.float32),
    }


class ViewSampleDataset(Dataset):
    """Item k = scene k of the concatenated files, with views drawn afresh each epoch.

    Deterministic: the views of item k in epoch e depend only on (seed, e, k), so a resumed
    run and any number of DataLoader workers see the same samples.
    """

    def __init__(self, paths: list[Path], num_sources: int, seed: int = 0):
        if not paths:
            raise UserError("no dataset files given (--data)")
        self.readers = [DatasetReader(p) for p in paths]
        sizes = {(r.info["width"], r.info["height"]) for r in self.readers}
        if len(sizes) != 1:
            raise UserError(f"datasets differ in image size: {sorted(sizes)}; render them with the same preset")
        for r in self.readers:
            if r.info["views_per_scene"] < num_sources + 1:
                raise UserError(
                    f"{r.path} has {r.info['views_per_scene']} views per scene; {num_sources} source views "
                    f"need at least {num_sources + 1}"
                )
        self.width, self.height = sizes.pop()
        self.items = [(k, i) for k, r in enumerate(self.readers) for i in range(len(r))]
        self.num_sources = num_sources
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        r, i = self.items[k]
        reader = self.readers[r]
        rng = np.random.default_rng([self.seed, self.epoch, k])
        chosen = rng.choice(reader.info["views_per_scene"], size=self.num_sources + 1, replace=False).tolist()
        scene = reader.scene(i, views=chosen)
        by_index = dict(zip(sorted(chosen), scene.views))
        views = [by_index[v] for v in chosen]
        src, tgt = view_tensors(views[1:]), view_tensors(views[:1])
        return {
            "src_images": src["images"],
            "src_K": src["K"],
            "src_camera_from_world": src["camera_from_world"],
            "tgt_image": tgt["images"][0],
            "tgt_K": tgt["K"][0],
            "tgt_world_from_camera": tgt["world_from_camera"][0],
        }
