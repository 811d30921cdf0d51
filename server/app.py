"""The ServerApp: FedAvg of the mVNeRF weights over the sites, a checkpoint after every round.

Weights are initialised once here and broadcast. Every update is checked before it is averaged
(same keys, shapes, dtypes, all finite); a bad one is logged with its node id and left out, and
the round goes on if at least `min-clients` good ones remain (otherwise the run fails). After each round: an atomic
checkpoint (`rounds/round-NNNN`) and a `metrics.jsonl` line; novel-view evaluation every
`eval-every` rounds when held-out data is configured.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import cast

from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from server.grid import PollingGrid
from server.validation import reply_problem, weighted_average
from shared.weights import Layout, array_record

log = logging.getLogger("fedgrasp.server")
app = ServerApp()


def record_bytes(record: ArrayRecord) -> int:
    return sum(len(a.data) for a in record.values())


class CheckedFedAvg(FedAvg):
    """FedAvg that validates every update and remembers each round's per-client figures.

    Each site's message also carries its `site-index` (0, 1, ... in the order of the node ids first
    seen; a new node gets the next free one), from which the site derives its own sampling seed
    (shared.federation.site_sampling_seed): two sites holding the same data train independently.
    """

    def __init__(self, layout: Layout, **kwargs):
        super().__init__(**kwargs)
        self.layout = layout  # the model travels packed (shared.weights)
        self.global_arrays: ArrayRecord | None = None
        self.rounds: dict[int, dict] = {}
        self.site_indices: dict[int, int] = {}

    def configure_train(self, server_round, arrays, config, grid):
        self.global_arrays = arrays
        messages = [self._for_site(m) for m in super().configure_train(server_round, arrays, config, grid)]
        self.rounds[server_round] = {
            "started": time.time(),
            "sent_bytes": record_bytes(arrays) * len(messages),
            "sent_to": [m.metadata.dst_node_id for m in messages],
        }
        return messages

    def _for_site(self, msg: Message) -> Message:
        """`msg` with its own config record, which names the destination's site index."""
        node = msg.metadata.dst_node_id
        if node not in self.site_indices:
            self.site_indices[node] = len(self.site_indices)
        config = ConfigRecord(
            {**cast(ConfigRecord, msg.content[self.configrecord_key]), "site-index": self.site_indices[node]}
        )
        content = RecordDict({self.arrayrecord_key: msg.content[self.arrayrecord_key], self.configrecord_key: config})
        return Message(content=content, message_type=msg.metadata.message_type, dst_node_id=node)

    def aggregate_train(self, server_round, replies):
        replies_at = time.time()  # every reply is in (or the round timed out)
        reference = self.layout.unpack({k: v.numpy() for k, v in self.global_arrays.items()})
        accepted, clients, received = [], [], 0
        for msg in replies:
            node = msg.metadata.src_node_id
            if msg.has_error():
                log.warning("round %d: node %s failed: %s", server_round, node, msg.error.reason)
                clients.append({"node": node, "status": "failed"})
                continue
            packed = metrics = None
            if "arrays" in msg.content.array_records and "metrics" in msg.content.metric_records:
                arrays = msg.content["arrays"]
                received += record_bytes(arrays)
                packed, metrics = {k: v.numpy() for k, v in arrays.items()}, dict(msg.content["metrics"])
            update, problem = reply_problem(self.layout, reference, packed, metrics)
            if problem is not None:
                log.warning("round %d: rejected the update of node %s: %s", server_round, node, problem)
                clients.append({"node": node, "status": "rejected", "reason": problem})
                continue
            accepted.append((update, int(metrics["num-examples"])))
            clients.append({"node": node, "status": "accepted", **metrics})
        info = self.rounds.setdefault(server_round, {"started": time.time(), "sent_bytes": 0})
        answered = {c["node"] for c in clients}
        # a site that never answered within the round timeout (an error reply may carry another node id,
        # so its site can show up here as well as under "failed")
        clients += [{"node": n, "status": "no reply"} for n in info.get("sent_to", []) if n not in answered]
        info.update(clients=clients, received_bytes=received, replies_at=replies_at)
        if len(accepted) < self.min_train_nodes:
            raise RuntimeError(
                f"round {server_round}: {len(accepted)} good updates, fewer than min-clients "
                f"{self.min_train_nodes}: {clients}"
            )
        averaged = weighted_average(accepted)
        total = sum(n for _, n in accepted)
        loss = sum(c["loss"] * c["num-examples"] for c in clients if c["status"] == "accepted") / total
        return (array_record(self.layout, averaged), MetricRecord({"loss": loss, "num-examples": total}))


def wait_for_sites(grid: Grid, expected: int, timeout: float) -> list[int]:
    """Block until `expected` SuperNodes are connected (the federation file's `clients`); their node ids."""
    deadline = time.monotonic() + timeout
    while len(nodes := list(grid.get_node_ids())) < expected:
        if time.monotonic() > deadline:
            raise RuntimeError(f"only {len(nodes)} of {expected} sites connected within {timeout:.0f} s")
        time.sleep(0.2)
    log.info("%d sites connected", len(nodes))
    return nodes


@app.main()
def main(grid: Grid, context: Context) -> None:
    from server.round_log import RoundLog
    from shared.checkpoint import load_checkpoint
    from shared.files import atomic_write_json
    from shared.nerf.run import build_model
    from shared.nerf.vit import PROVENANCE_KEYS, weights_provenance
    from shared.presets import get_preset

    cfg = context.run_config
    run_dir = Path(str(cfg["run-dir"]))
    preset = get_preset(str(cfg["preset"]))
    offset = int(cfg["round-offset"])
    rounds = int(cfg["rounds"])
    resume_from = str(cfg["resume-from"])
    if resume_from:
        state, sidecar = load_checkpoint(Path(resume_from))
        provenance = {k: sidecar.get(k) for k in PROVENANCE_KEYS}
    else:
        vit_weights = str(cfg.get("vit-weights", ""))
        model, report = build_model(preset, Path(vit_weights) if vit_weights else None, int(cfg["seed"]))
        state, provenance = model.state_dict(), weights_provenance(report)
    layout = Layout.of(state)
    initial = array_record(layout, state)
    nodes = wait_for_sites(grid, int(cfg["clients"]), float(cfg["round-timeout"]))
    # after the start, a round needs only min-clients sites: a site that drops out does not stall the run
    strategy = CheckedFedAvg(
        layout,
        fraction_train=1.0,
        fraction_evaluate=0.0,
        min_train_nodes=int(cfg["min-clients"]),
        min_available_nodes=int(cfg["min-clients"]),
    )
    strategy.site_indices = {node: i for i, node in enumerate(sorted(nodes))}
    book = RoundLog(
        run_dir,
        preset,
        offset,
        strategy,
        eval_every=int(cfg["eval-every"]),
        eval_data=[Path(p) for p in str(cfg["eval-data"]).split(",") if p],
        views=int(cfg["views"]),
        provenance=provenance,
    )
    strategy.start(
        grid=PollingGrid(grid),
        initial_arrays=initial,
        num_rounds=rounds - offset,
        timeout=float(cfg["round-timeout"]),
        train_config=ConfigRecord(
            {
                "preset": preset.name,
                "rounds": rounds,
                "round-offset": offset,
                "views": int(cfg["views"]),
                "seed": int(cfg["seed"]),
            }
        ),
        evaluate_fn=book.after_round,
    )
    atomic_write_json(run_dir / "finished.json", {"rounds": rounds})
