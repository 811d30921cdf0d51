"""The ClientApp: each round, load the global weights, train one local epoch, reply.

Flower starts this in a fresh process per message, so the site's data lives on disk (see
`site_data`). The reply holds only weights and metrics; images never leave the site.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from client.timing import process_started_at

app = ClientApp()


@app.train()
def train(msg: Message, context: Context) -> Message:
    import torch

    from scenarios.site_data import site_datasets
    from shared.nerf.data import ViewSampleDataset
    from shared.nerf.model import MVNeRF
    from shared.nerf.run import default_device
    from shared.nerf.train import epoch_steps, make_optimizer, train_epoch
    from shared.presets import get_preset
    from shared.weights import Layout

    entered, start = time.time(), time.perf_counter()
    node, config = context.node_config, msg.content["config"]
    fault = str(node.get("fault", ""))  # test-only: "hang" never answers, "nan" sends non-finite weights
    if fault == "hang":
        time.sleep(10**6)
    preset = get_preset(str(config["preset"]))
    seed = int(node.get("seed", 0))
    paths = site_datasets(str(node["scenario"]), preset, seed, Path(str(node["data-dir"])), str(node.get("ycb-root", "")) or None)
    dataset = ViewSampleDataset(paths, num_sources=int(config["views"]), seed=seed)

    device = default_device()
    model = MVNeRF(preset.nerf)
    layout = Layout.of(model.state_dict())  # the model travels packed (shared.weights)
    flat = {k: v.numpy() for k, v in msg.content["arrays"].items()}
    problem = layout.problem(flat)
    if problem is not None:
        raise ValueError(f"the global model does not match this site's preset {preset.name}: {problem}")
    model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in layout.unpack(flat).items()})
    model.to(device)
    optimizer = make_optimizer(model, preset.nerf_train)
    global_round = int(config["server-round"]) + int(config["round-offset"])  # 1-based
    per_epoch = epoch_steps(dataset, preset.nerf_train)
    result = train_epoch(model, optimizer, dataset, preset.nerf_train, epoch=global_round - 1,
                         global_step=(global_round - 1) * per_epoch, total_steps=int(config["rounds"]) * per_epoch,
                         seed=seed, device=device)
    trained = time.time()
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    if fault == "nan":
        state = {k: v.clone().fill_(float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    record_dir = str(node.get("record-updates", ""))
    if record_dir:  # tests compare the server's average with what the sites sent
        from shared.checkpoint import save_checkpoint

        Path(record_dir).mkdir(parents=True, exist_ok=True)
        save_checkpoint(Path(record_dir) / f"round-{global_round:04d}-{context.node_id}", state,
                        {"round": global_round, "num-examples": result.examples})
    metrics = MetricRecord({
        "num-examples": result.examples, "loss": result.loss, "steps": result.steps,
        "train-seconds": result.data_seconds + result.compute_seconds, "client-seconds": time.perf_counter() - start,
        "data-share": result.data_seconds / max(1e-9, result.data_seconds + result.compute_seconds),
        # wall-clock stamps for the round-overhead breakdown (tests/bench/bench_federation.py)
        "process-started-at": process_started_at(), "entered-at": entered, "trained-at": trained, "left-at": time.time(),
    })
    packed = ArrayRecord(OrderedDict((k, Array(v)) for k, v in layout.pack(state).items()))
    return Message(content=RecordDict({"arrays": packed, "metrics": metrics}), reply_to=msg)
