"""The ClientApp: each round, load the global weights, train one local epoch, reply.

Flower starts this in a fresh process per message, so the site's data lives on disk (see
`site_data`). The reply holds only weights and metrics; images never leave the site.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from client.timing import process_started_at

if TYPE_CHECKING:
    from shared.presets import Preset

app = ClientApp()


@app.train()
def train(msg: Message, context: Context) -> Message:
    from shared.nerf.site_round import train_site_round
    from shared.weights import array_record

    entered, start = time.time(), time.perf_counter()
    node, config = context.node_config, cast(ConfigRecord, msg.content["config"])
    fault = str(node.get("fault", ""))  # test-only: "hang" never answers, "nan" sends non-finite weights
    if fault == "hang":
        time.sleep(10**6)
    site = site_setup(node, config)
    global_round = config_int(config, "server-round") + config_int(config, "round-offset")  # 1-based
    training = time.perf_counter()
    update = train_site_round(
        {k: v.numpy() for k, v in cast(ArrayRecord, msg.content["arrays"]).items()},
        site.preset,
        site.paths,
        views=config_int(config, "views"),
        seed=site.sampling_seed,
        global_round=global_round,
        rounds=config_int(config, "rounds"),
    )
    trained, state, result = time.time(), update.state, update.result
    train_seconds, step_seconds = time.perf_counter() - training, result.data_seconds + result.compute_seconds
    if fault == "nan":
        state = {k: v.clone().fill_(float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    if str(node.get("record-updates", "")):  # tests compare the server's average with what the sites sent
        record_update(
            Path(str(node["record-updates"])),
            f"round-{global_round:04d}-{context.node_id}",
            state,
            {"round": global_round, "num-examples": result.examples},
        )
    metrics = MetricRecord(
        {
            "num-examples": result.examples,
            "loss": result.loss,
            "steps": result.steps,
            "train-seconds": train_seconds,  # the round's training: set-up (model, data, weights) and steps
            "step-seconds": step_seconds,  # the steps alone (data wait + compute)
            "threads": site.threads,
            "client-seconds": time.perf_counter() - start,
            "data-share": result.data_seconds / max(1e-9, step_seconds),
            "site-index": site.index,
            "sampling-seed": site.sampling_seed,
            # wall-clock stamps for the round-overhead breakdown (tests/bench/bench_federation.py)
            "process-started-at": process_started_at(),
            "entered-at": entered,
            "trained-at": trained,
            "left-at": time.time(),
        }
    )
    packed = array_record(update.layout, state)
    return Message(content=RecordDict({"arrays": packed, "metrics": metrics}), reply_to=msg)


@dataclass(frozen=True)
class SiteSetup:
    preset: Preset
    paths: list[Path]  # the site's datasets
    threads: int  # torch threads for this round
    index: int  # the site's index in the federation
    sampling_seed: int  # of its training draws


def site_setup(node, config: ConfigRecord) -> SiteSetup:
    """This round's preset, the site's data (rendered on first use), its threads (set here) and seeds."""
    import torch

    from client.threads import site_threads
    from scenarios.site_data import site_datasets
    from shared.federation import site_sampling_seed
    from shared.presets import get_preset

    threads = site_threads(int(cast(int, node.get("threads", 0))))
    torch.set_num_threads(threads)
    preset = get_preset(str(config["preset"]))
    ycb_root = str(node.get("ycb-root", "")) or None
    paths = site_datasets(
        str(node["scenario"]), preset, int(node.get("seed", 0)), Path(str(node["data-dir"])), ycb_root
    )
    # this site's index: `client --site-index` if given, else the one the server assigned (server/app.py)
    index = int(cast(int, node["site-index"])) if "site-index" in node else config_int(config, "site-index")
    return SiteSetup(preset, paths, threads, index, site_sampling_seed(config_int(config, "seed"), index))


def config_int(config: ConfigRecord, key: str) -> int:
    """An integer the server put in the round's config (server/app.py; Flower's own server-round)."""
    return int(cast(int, config[key]))


def record_update(folder: Path, name: str, state, sidecar: dict) -> None:
    from shared.checkpoint import save_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / name, state, sidecar)
