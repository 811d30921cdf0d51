"""A federated site's round: the global backbone's weights in, one local epoch, new weights out.

The weights travel packed as one flat array per dtype (`shared.weights.Layout`); the images
never leave the site. What the ClientApp calls; no Flower here.
"""

from __future__ import annotations

from dataclasses import dataclass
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


def train_site_round(
    packed: dict[str, np.ndarray],
    preset: Preset,
    datasets: list[Path],
    *,
    views: int,
    seed: int,
    global_round: int,
    rounds: int,
    device: torch.device | None = None,
) -> SiteUpdate:
    """Load the packed global weights, train one local epoch (round `global_round`, 1-based, of
    `rounds`: the learning-rate schedule runs over the whole federation), return the result."""
    device = device or default_device()
    dataset = ViewSampleDataset(datasets, num_sources=views, seed=seed)
    model = MVNeRF(preset.nerf)
    layout = Layout.of(model.state_dict())
    problem = layout.problem(packed)
    if problem is not None:
        raise ValueError(f"the global model does not match this site's preset {preset.name}: {problem}")
    model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in layout.unpack(packed).items()})
    model.to(device)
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
        device=device,
    )
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return SiteUpdate(state, layout, result)
