"""A site's round apart from Flower: what the ClientApp hands over, what comes back, and the
training in between (data, threads, seeds, the local epoch, the round log's figures).

`Site.run` is what the site worker (client/worker.py) runs for every round of a federation in
one process; the ClientApp runs it in its own process when no worker is there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.federation.settings import NodeSettings, RoundSettings

if TYPE_CHECKING:
    from shared.nerf.site_round import SiteRounds

Metric = int | float  # what Flower's MetricRecord holds


@dataclass
class RoundRequest:
    node: NodeSettings  # the SuperNode's node config (client/cli.py)
    round: RoundSettings  # the server's round config (server/app.py; Flower's server-round)
    packed: dict[str, np.ndarray]  # the global weights (shared.federation.packing)
    node_id: int = 0  # Flower's id of this SuperNode

    @staticmethod
    def of(node_config: dict[str, Any], round_config: dict[str, Any], packed: dict[str, np.ndarray], node_id: int):
        """A request from the records Flower hands the ClientApp."""
        return RoundRequest(
            NodeSettings.from_config(node_config), RoundSettings.from_config(round_config), packed, node_id
        )


@dataclass
class RoundReply:
    packed: dict[str, np.ndarray]  # the site's new weights
    metrics: dict[str, Metric]  # for the round log (server/round_log.py)


@dataclass
class Site:
    """What a site keeps between rounds: its model and dataset (shared.nerf.site_round)."""

    rounds: SiteRounds | None = None
    datasets: dict[tuple, list[Path]] = field(default_factory=dict)  # (scenario, preset, seed, dir) -> files

    def run(self, request: RoundRequest) -> RoundReply:
        """Train one local epoch from the request's global weights; the reply's weights and metrics."""
        import torch

        from client.threads import site_threads
        from shared.config.presets import get_preset
        from shared.federation.file import site_sampling_seed
        from shared.nerf.schedule import EpochSchedule
        from shared.nerf.site_round import SiteRounds

        node, config = request.node, request.round
        start = time.perf_counter()
        threads = site_threads(node.threads)
        torch.set_num_threads(threads)
        if config.preset not in node.allow_preset:  # the preset and views set this site's cost
            raise ValueError(f"this site does not allow preset {config.preset[:40]!r} (--allow-preset)")
        if str(config.views) not in node.allow_views:
            raise ValueError(f"this site does not allow {config.views} source views (--allow-views)")
        preset = get_preset(config.preset)
        # this site's index: `client --site-index` if given, else the one the server assigned (server/app.py)
        index = node.site_index if node.site_index >= 0 else config.site_index
        seed = site_sampling_seed(config.seed, index)
        self.rounds = self.rounds or SiteRounds()
        update = self.rounds.train(
            request.packed,
            preset,
            self.site_datasets(node, preset),
            views=config.views,
            seed=seed,
            global_round=config.global_round,
            rounds=config.rounds,
            schedule=EpochSchedule(*config.schedule_rounds()),
        )
        trained, state, result = time.time(), update.state, update.result
        step_seconds = result.data_seconds + result.compute_seconds
        metrics: dict[str, Metric] = {
            "num-examples": result.examples,
            "loss": result.loss,
            "steps": result.steps,
            "train-seconds": time.perf_counter() - start,  # the round's training: set-up (data, weights) and steps
            "step-seconds": step_seconds,  # the steps alone (data wait + compute)
            "threads": threads,
            "data-share": result.data_seconds / max(1e-9, step_seconds),
            "site-index": index,
            "sampling-seed": seed,
            "trained-at": trained,  # wall clock, for the round-overhead breakdown (tests/bench/bench_federation.py)
        }
        return RoundReply(update.layout.pack(state), metrics)

    def site_datasets(self, node: NodeSettings, preset: Any) -> list[Path]:
        """The site's dataset files for `preset`, rendered on first use (scenarios.site_data)."""
        from scenarios.site_data import site_datasets

        key = (node.scenario, preset.name, node.seed, node.data_dir)
        if key not in self.datasets:
            self.datasets[key] = site_datasets(
                node.scenario, preset, node.seed, Path(node.data_dir), node.ycb_root or None
            )
        return self.datasets[key]
