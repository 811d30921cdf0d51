"""A federated site's rounds: the global backbone's weights in, one local epoch, new weights out.

The weights travel packed as one flat array per dtype (`shared.federation.packing.Layout`); the images
never leave the site. A `SiteRounds` keeps the site's model and dataset between the rounds it
runs (the site worker runs every round of a federation in one process; see client/worker.py),
so a round costs its training steps and a weight copy, not a model build, a data open and
the start of DataLoader worker processes. A
round's result depends only on its inputs: the same weights, data, seed and round give the same
update whether the model is new or reused (tests/test_site_worker.py). No Flower here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.config.nerf import TrainConfig
from shared.config.presets import Preset
from shared.engine.training import EpochLoader, EpochResult
from shared.federation.packing import Layout
from shared.nerf.build import default_device
from shared.nerf.data import ViewSampleDataset
from shared.nerf.model import MVNeRF
from shared.nerf.schedule import EpochSchedule
from shared.nerf.train import epoch_loader, epoch_steps, make_optimizer, train_epoch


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
    _data: tuple[tuple, ViewSampleDataset, EpochLoader] | None = None  # (key, dataset, its loader)

    def model(self, preset: Preset) -> tuple[MVNeRF, Layout]:
        if self._model is None or self._model[0] != preset.name:
            self._model = None  # let the old one go before building the new one
            model = MVNeRF(preset.nerf)
            self._model = (preset.name, model.to(self.device), Layout.of(model.state_dict()))
        return self._model[1], self._model[2]

    def data(self, paths: list[Path], views: int, seed: int, cfg: TrainConfig) -> tuple[ViewSampleDataset, EpochLoader]:
        """The site's dataset and its loader, whose worker processes stay between rounds."""
        key = (tuple(str(p) for p in paths), views, seed, cfg.batch_size, cfg.workers)
        if self._data is None or self._data[0] != key:
            self._data = None  # the old loader's workers end before new ones start
            dataset = ViewSampleDataset(paths, num_sources=views, seed=seed)
            self._data = (key, dataset, epoch_loader(dataset, cfg, seed))
        return self._data[1], self._data[2]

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
        schedule: EpochSchedule | None = None,
    ) -> SiteUpdate:
        """Load the packed global weights, train one local epoch (round `global_round`, 1-based, of
        `rounds`: the learning-rate schedule runs over the whole federation, `schedule` in rounds,
        default the plain one of `rounds`), return the result. The optimiser starts afresh each
        round (FedAvg averages weights only)."""
        dataset, loader = self.data(datasets, views, seed, preset.nerf_train)
        model, layout = self.model(preset)
        problem = layout.problem(packed)
        if problem is not None:
            raise ValueError(f"the global model does not match this site's preset {preset.name}: {problem}")
        bad = [k for k, v in packed.items() if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v))]
        if bad:
            raise ValueError(f"the global model is not finite (NaN or inf in its {', '.join(bad)} weights)")
        model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in layout.unpack(packed).items()})
        optimizer = make_optimizer(model, preset.nerf_train)
        per_epoch = epoch_steps(dataset, preset.nerf_train)
        result = train_epoch(
            model,
            optimizer,
            loader,
            preset.nerf_train,
            epoch=global_round - 1,
            global_step=(global_round - 1) * per_epoch,
            total_steps=rounds * per_epoch,
            seed=seed,
            device=self.device,
            schedule=(schedule or EpochSchedule(rounds, rounds)).in_steps(per_epoch),
        )
        state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        return SiteUpdate(state, layout, result)
