"""Grasp-training samples: per scene, the camera measurements and one demonstration of that scene.

Item k is the k-th scene (over all files) that holds at least one demonstration. Each epoch
draws afresh, from (seed, epoch, k) only, which source views and which demonstration the item
uses and which window of the demonstration's trajectory the trajectory loss sees, so a resumed
run and any number of DataLoader workers see the same samples.

With a CLIP model (the `clip` variant, thesis 5.2) an item also carries its demonstration's
prompt (shared.language.prompts: fixed per demonstration, from the run's seed), the prompt's text
vector, the CLIP patch grid of its source view (both computed once per view and prompt and kept),
and the grasps demonstrated on the scene's *other* objects, which the pose loss scores as
negatives for this prompt (`others`, padded with copies of the positive and masked).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from shared.base.errors import UserError
from shared.dataset import DatasetReader
from shared.language.clip import Clip
from shared.language.prompts import Prompt, demonstration_prompts
from shared.nerf.data import view_tensors

WINDOW = 6  # consecutive demonstration poses per trajectory-loss window (thesis 4.2.1)


def trajectory_window(trajectory: np.ndarray, start: int, length: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Poses a_t (length, 7) and their successors a_{t+1} (length, 7) from sample `start` on.

    Past the last sample the final pose is repeated (the demonstration holds its grasp)."""
    idx = np.minimum(np.arange(start, start + length + 1), len(trajectory) - 1)
    poses = trajectory[idx]
    return poses[:-1], poses[1:]


MAX_OTHERS = 8  # other objects' grasps per item (prism-simple scenes hold 2-5 objects)
# what the clip variant does with the grasps demonstrated on the scene's other objects (the thesis is
# silent): "negatives" scores them against the prompted one in the pose loss; "ignored" leaves them out
OTHER_OBJECTS = ("negatives", "ignored")


class GraspSampleDataset(Dataset):
    def __init__(
        self,
        paths: list[Path],
        num_views: int,
        seed: int = 0,
        clip: Clip | None = None,
        other_objects: str = "negatives",
    ):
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
        self.clip, self.other_objects = clip, other_objects
        if other_objects not in OTHER_OBJECTS:
            raise UserError(f"other objects' grasps are one of {', '.join(OTHER_OBJECTS)}, not {other_objects!r}")
        if clip is not None and num_views != 1:
            raise UserError("the clip variant conditions a 1-view backbone (thesis 5.2): use --views 1")
        self._grids: dict[tuple[int, int, int], torch.Tensor] = {}
        self._texts: dict[str, torch.Tensor] = {}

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
        d = int(rng.integers(demos))
        demo = scene.demos[d]
        start = int(rng.integers(max(1, len(demo.trajectory) - 1)))
        current, following = trajectory_window(demo.trajectory, start)
        item = {
            "images": views["images"],
            "K": views["K"],
            "camera_from_world": views["camera_from_world"],
            "grasp": torch.tensor(demo.grasp.as_array(), dtype=torch.float32),
            "window": torch.tensor(current, dtype=torch.float32),
            "window_next": torch.tensor(following, dtype=torch.float32),
        }
        if self.clip is not None:
            item.update(self._language(r, i, chosen[0], scene, d, views["images"][0]))
        return item

    def prompts(self) -> list[dict]:
        """Every item's prompts, one per demonstration (what the run stores beside its config)."""
        wanted, out = {(r, i) for r, i, _ in self.items}, []
        for r, reader in enumerate(self.readers):
            for i, record in enumerate(reader.records()):
                if (r, i) in wanted:
                    prompts = [p.to_record() for p in self._prompts(record)]
                    out.append({"file": str(reader.path), "scene": i, "prompts": prompts})
        return out

    def _prompts(self, record: dict) -> list[Prompt]:
        return demonstration_prompts(record, self.seed)

    def _language(self, r: int, i: int, view: int, scene, d: int, image: torch.Tensor) -> dict[str, torch.Tensor]:
        assert self.clip is not None
        prompt = self._prompts(scene.record)[d]
        if (r, i, view) not in self._grids:
            self._grids[(r, i, view)] = self.clip.image_grid(image[None])[0]
        if prompt.query not in self._texts:
            self._texts[prompt.query] = self.clip.text([prompt.query])[0]
        grasp = torch.tensor(scene.demos[d].grasp.as_array(), dtype=torch.float32)
        others = [
            torch.tensor(o.grasp.as_array(), dtype=torch.float32)
            for o in scene.demos
            if o.object_index != prompt.object
        ]
        others = others[:MAX_OTHERS]
        mask = torch.zeros(MAX_OTHERS, dtype=torch.bool)
        mask[: len(others)] = True
        padded = torch.stack(others + [grasp] * (MAX_OTHERS - len(others)))
        out = {"clip_grid": self._grids[(r, i, view)], "text": self._texts[prompt.query]}
        return {**out, "others": padded, "others_mask": mask} if self.other_objects == "negatives" else out
