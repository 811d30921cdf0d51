"""A federated site's rounds: the global backbone's weights in, one local epoch, new weights out.

The weights travel packed as one flat array per dtype (`shared.weights.Layout`); the images
never leave the site. A `SiteRounds` keeps the site's model and dataset between the rounds it
runs (the site worker runs every round of a federation in one process; see client/worker.py),
so a round costs its training steps and a weight copy, not a model build and a data open. A
round's result depends only on its inputs: the same weights, data, seed and round give the same
update whether the model is new or reused (tests/test_site_worker.py). No Flower here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.run import default_device
from shared.nerf.train import epoch_steps, make_optimizer, train_epoch
from shared.presets import Preset
from shared.training import EpochResult
from shared.weights import Layout


@dataclass
class SiteUpdate:
    state: dict[str, torch.Tensor]  # the trained weights (CPU)
    layout: Layout  # how they pack
    result: EpochResult


@dataclass
class SiteRounds:
    """One site's model and dataset, built on first use and kept while the preset and data stay."""

    device: torch.device = field(default_factory=default_device)
    _model: tuple[str, MVNeRF, Layout] | None = None  # (preset name, model, its layout)
    _dataset: tuple[tuple, ViewSampleDataset] | None = None  # ((paths, views, seed), dataset)

    def model(self, preset: Preset) -> tuple[MVNeRF, Layout]:
        if self._model is None or self._model[0] != preset.name:
            self._model = None  # let the old one go before building the new one
            model = MVNeRF(preset.nerf)
            self._model = (preset.name, model.to(self.device), Layout.of(model.state_dict()))
        return self._model[1], self._model[2]

    def dataset(self, paths: list[Path], views: int, seed: int) -> ViewSampleDataset:
        key = (tuple(str(p) for p in paths), views, seed)
        if self._dataset is None or self._dataset[0] != key:
            self._dataset = (key, ViewSampleDataset(paths, num_sources=views, seed=seed))
        return self._dataset[1]

    def train(
        self,
        packed: dict[str, np.ndarray],
        preset: Preset,
        datasets: list[Path],
        *,
        views: int,
        seed: int,
        global_round: int,
        rounds: int,
    ) -> SiteUpdate:
        """Load the packed global weights, train one local epoch (round `global_round`, 1-based, of
        `rounds`: the learning-rate schedule runs over the whole federation), return the result.
        The optimiser starts afresh each round (FedAvg averages weights only)."""
        dataset = self.dataset(datasets, views, seed)
        model, layout = self.model(preset)
        problem = layout.problem(packed)
        if problem is not None:
            raise ValueError(f"the global model does not match this site's preset {preset.name}: {problem}")
        model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in layout.unpack(packed).items()})
        optimizer = make_optimizer(model, preset.nerf_train)
        per_epoch = epoch_steps(dataset, preset.nerf_train)
        result = train_epoch(
            model,
            optimizer,
            dataset,
            preset.nerf_train,
            epoch=global_round - 1,
            global_step=(global_round - 1) * per_epoch,
            total_steps=rounds * per_epoch,
            seed=seed,
            device=self.device,
        )
        state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        return SiteUpdate(state, layout, result)
