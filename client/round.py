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

if TYPE_CHECKING:
    from shared.nerf.site_round import SiteRounds

Metric = int | float  # what Flower's MetricRecord holds


@dataclass
class RoundRequest:
    node: dict[str, Any]  # the SuperNode's node config (client/cli.py)
    config: dict[str, Any]  # the server's round config (server/app.py; Flower's server-round)
    packed: dict[str, np.ndarray]  # the global weights (shared.weights)
    node_id: int = 0  # Flower's id of this SuperNode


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
        from shared.federation import site_sampling_seed
        from shared.nerf.site_round import SiteRounds
        from shared.presets import get_preset

        node, config = request.node, request.config
        start = time.perf_counter()
        threads = site_threads(int(node.get("threads", 0)))
        torch.set_num_threads(threads)
        allowed_presets = str(node.get("allow-preset", "")).split(",")
        if str(config["preset"]) not in allowed_presets:  # the preset and views set this site's cost
            raise ValueError(f"this site does not allow preset {str(config['preset'])[:40]!r} (--allow-preset)")
        if str(config["views"]) not in str(node.get("allow-views", "")).split(","):
            raise ValueError(f"this site does not allow {str(config['views'])[:8]} source views (--allow-views)")
        preset = get_preset(str(config["preset"]))
        # this site's index: `client --site-index` if given, else the one the server assigned (server/app.py)
        index = int(node["site-index"]) if "site-index" in node else int(config["site-index"])
        seed = site_sampling_seed(int(config["seed"]), index)
        global_round = int(config["server-round"]) + int(config["round-offset"])  # 1-based
        self.rounds = self.rounds or SiteRounds()
        update = self.rounds.train(
            request.packed,
            preset,
            self.site_datasets(node, preset),
            views=int(config["views"]),
            seed=seed,
            global_round=global_round,
            rounds=int(config["rounds"]),
        )
        trained, state, result = time.time(), update.state, update.result
        step_seconds = result.data_seconds + result.compute_seconds
        if str(node.get("fault", "")) == "nan":  # test-only: a site that sends non-finite weights
            state = {k: v.clone().fill_(float("nan")) if v.is_floating_point() else v for k, v in state.items()}
        if str(node.get("record-updates", "")):  # tests compare the server's average with what the sites sent
            name = f"round-{global_round:04d}-{request.node_id}"
            record_update(Path(str(node["record-updates"])), name, state, global_round, result.examples)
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

    def site_datasets(self, node: dict[str, Any], preset: Any) -> list[Path]:
        """The site's dataset files for `preset`, rendered on first use (scenarios.site_data)."""
        from scenarios.site_data import site_datasets

        scenario, seed, data_dir = str(node["scenario"]), int(node.get("seed", 0)), Path(str(node["data-dir"]))
        key = (scenario, preset.name, seed, str(data_dir))
        if key not in self.datasets:
            ycb_root = str(node.get("ycb-root", "")) or None
            self.datasets[key] = site_datasets(scenario, preset, seed, data_dir, ycb_root)
        return self.datasets[key]


def record_update(folder: Path, name: str, state, global_round: int, examples: int) -> None:
    from shared.checkpoint import save_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / name, state, {"round": global_round, "num-examples": examples})
