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

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.exception import PrivacyBudgetExhausted
from flwr.serverapp.strategy import FedAvg

from server.aggregation import Aggregator, distance
from server.grid import PollingGrid, objects_for
from server.privacy import PrivacyLedger, add_noise, unclipped
from server.secure import SecureFedAvg, run_secure
from server.validation import reply_problem, short, site_metrics
from shared.base.processes import die_with_parent
from shared.federation.codec import FLOAT, PREFIX, Codec, shapes_text
from shared.federation.packing import Layout, array_record
from shared.federation.settings import RoundSettings, RunSettings

log = logging.getLogger("fedgrasp.server")
app = ServerApp()


def record_bytes(record: ArrayRecord) -> int:
    return sum(len(a.data) for a in record.values())


class CheckedFedAvg(FedAvg):
    """FedAvg that validates every update and remembers each round's per-client figures.

    Each site's message also carries its `site-index` (0, 1, ... in the order of the node ids first
    seen; a new node gets the next free one), from which the site derives its own sampling seed
    (shared.federation.file.site_sampling_seed): two sites holding the same data train independently.
    """

    def __init__(self, layout: Layout, aggregation: Aggregator, ledger: PrivacyLedger | None = None, **kwargs):
        super().__init__(**kwargs)
        self.layout = layout  # the model travels packed (shared.federation.packing)
        self.aggregation = aggregation
        self.ledger = ledger  # differential privacy's accounting (server/privacy.py); None when off
        self.round_offset = 0  # rounds done before this submission (a resumed run)
        self.codec = Codec()  # what the sites send (shared/federation/codec.py): none, their whole weights
        self.shapes = [e.shape for e in layout.entries if e.dtype == FLOAT]
        self.global_arrays: ArrayRecord | None = None
        self.rounds: dict[int, dict] = {}
        self.site_indices: dict[int, int] = {}

    def configure_train(self, server_round, arrays, config, grid):
        if self.ledger is not None:
            self.ledger.check_next(server_round + self.round_offset)  # Flower's PrivacyBudgetExhausted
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
        replies = list(replies)
        reference = self.layout.unpack({k: v.numpy() for k, v in self.global_arrays.items()})
        checked = [self._checked(server_round, reference, msg) for msg in replies]
        clients = [entry for entry, _ in checked]
        good = [(msg, entry, update) for msg, (entry, update) in zip(replies, checked, strict=True) if update]
        ratios = self.aggregation.far_updates(reference, [update for _, _, update in good])
        for (_, entry, _), ratio in zip(good, ratios, strict=True):
            if self.aggregation.settings.screen_distance and ratio > self.aggregation.settings.screen_distance:
                entry.update(
                    status="rejected", reason=f"update {ratio:.3g}x the round's median distance from the global model"
                )
                log.warning(
                    "round %d: rejected the update of node %s: %s", server_round, entry["node"], entry["reason"]
                )
        good = [g for g in good if g[1]["status"] == "accepted" and self._clipped(server_round, reference, *g[1:])]
        weights = self.aggregation.weights([int(entry["metrics"]["num-examples"]) for _, entry, _ in good])
        if self.ledger is not None and self.ledger.privacy.mode == "central":
            weights = [1] * len(good)  # the noise is calibrated to the equal-weight mean (server/privacy.py)
        for (_, entry, _), weight in zip(good, weights, strict=True):
            entry["weight"] = weight  # the examples it counted for (shared/aggregation.py's caps)
        info = self.rounds.setdefault(server_round, {"started": time.time(), "sent_bytes": 0})
        answered = {c["node"] for c in clients}
        # a site that never answered within the round timeout (an error reply may carry another node id,
        # so its site can show up here as well as under "failed")
        clients += [{"node": n, "status": "no reply"} for n in info.get("sent_to", []) if n not in answered]
        received = sum(
            record_bytes(m.content["arrays"])
            for m in replies
            if not m.has_error() and "arrays" in m.content.array_records
        )
        info.update(clients=clients, received_bytes=received, replies_at=replies_at)
        if len(good) < self.min_train_nodes:
            raise RuntimeError(
                f"round {server_round}: {len(good)} good updates, fewer than min-clients "
                f"{self.min_train_nodes}: {clients}"
            )
        losses = [entry["metrics"]["loss"] for _, entry, _ in good]
        loss = sum(x * w for x, w in zip(losses, weights, strict=True)) / sum(weights)
        combined = self.aggregation.combine([u for _, _, u in good], weights, [m for m, _, _ in good])
        if self.ledger is not None:
            info["privacy"] = self._released(server_round, combined, len(good))
        return (array_record(self.layout, combined), MetricRecord({"loss": loss, "num-examples": sum(weights)}))

    def _decoded(self, sent: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray] | None, str | None]:
        """(the packed weights an encoded reply stands for, or why it is not one of this round's codec)."""
        assert self.global_arrays is not None
        start = self.global_arrays[FLOAT].numpy()
        encoded = {k.removeprefix(PREFIX): v for k, v in sent.items() if k.startswith(PREFIX)}
        try:
            delta = self.codec.decode(encoded, self.shapes, start.size)
        except (KeyError, ValueError) as e:
            return None, f"not an update in codec {self.codec.name!r}: {e}"
        rest = {k: v for k, v in sent.items() if not k.startswith(PREFIX)}
        return {**rest, FLOAT: start + delta}, None

    def _clipped(self, server_round: int, reference: dict, entry: dict, update: dict) -> bool:
        """Under central DP, whether the update is within the clip norm (else it is rejected)."""
        if self.ledger is None or self.ledger.privacy.mode != "central":
            return True
        problem = unclipped(self.ledger.privacy, reference, update)
        if problem is not None:
            entry.update(status="rejected", reason=problem)
            log.warning("round %d: rejected the update of node %s: %s", server_round, entry["node"], problem)
        return problem is None

    def _released(self, server_round: int, combined: dict, sites: int) -> dict:
        """Central DP's noise on the mean, and the round composed into the accountant: its log entry."""
        assert self.ledger is not None
        std = add_noise(self.ledger.privacy, combined, sites) if self.ledger.privacy.mode == "central" else 0.0
        entry = {**self.ledger.release(sites), "noise_std": std, "accountant": self.ledger.state()}
        spent = (
            "unbounded (no noise)" if entry["epsilon"] is None else f"{entry['epsilon']:.4g} at δ = {entry['delta']:g}"
        )
        log.info(
            "round %d: ε %s (%s DP, z = %g, C = %g, %d sites)",
            server_round + self.round_offset, spent, entry["mode"], entry["noise_multiplier"], entry["clip_norm"], sites,
        )  # fmt: skip
        return entry

    def _checked(self, server_round: int, reference: dict, msg: Message) -> tuple[dict, dict]:
        """(the round log's entry for this reply, its unpacked update: empty unless it passed every check)."""
        node = msg.metadata.src_node_id
        if msg.has_error():
            log.warning("round %d: node %s failed: %s", server_round, node, short(msg.error.reason))
            return {"node": node, "status": "failed"}, {}
        packed = metrics = None
        if "arrays" in msg.content.array_records and "metrics" in msg.content.metric_records:
            arrays = msg.content.array_records["arrays"]
            packed, metrics = {k: v.numpy() for k, v in arrays.items()}, dict(msg.content.metric_records["metrics"])
        problem = None
        if self.codec.on and packed is not None:  # decoded before any check (shared/federation/codec.py)
            packed, problem = self._decoded(packed)
        if problem is None:
            update, problem = reply_problem(self.layout, reference, packed, metrics)
        if problem is not None:
            log.warning("round %d: rejected the update of node %s: %s", server_round, node, short(problem))
            return {"node": node, "status": "rejected", "reason": short(problem)}, {}
        assert metrics is not None  # checked by reply_problem
        kept, ignored = site_metrics(metrics)
        return {
            "node": node,
            "status": "accepted",
            "metrics": kept,
            "update_norm": distance(
                reference, update
            ),  # L2 over the floats, as sent: what a DP clip norm is chosen from
            **({"ignored": ignored} if ignored else {}),
        }, update


def build_strategy(run: RunSettings, layout: Layout, state: dict, round_config: dict, ledger_state: dict | None = None):
    """The plain path's checked FedAvg (or robust aggregator), or SecAgg+'s legacy FedAvg. After the
    start, a round needs only min-clients sites: a site that drops out does not stall the run."""
    least, settings = run.min_clients, run.aggregation_settings()
    if settings.secure_aggregation:
        return SecureFedAvg(
            layout,
            layout.pack(state),
            round_config,
            settings.expected_examples,
            fraction_fit=1.0,
            fraction_evaluate=0.0,
            min_fit_clients=least,
            min_available_clients=least,
        )
    privacy = run.privacy()
    strategy = CheckedFedAvg(
        layout,
        Aggregator(settings),
        PrivacyLedger(privacy, run.clients, ledger_state) if privacy.on else None,
        fraction_train=1.0,
        fraction_evaluate=0.0,
        min_train_nodes=least,
        min_available_nodes=least,
    )
    strategy.round_offset = run.round_offset
    strategy.codec = Codec.parse(run.codec)
    return strategy


def round_settings(run: RunSettings, preset: str, layout: Layout) -> dict:
    """What every site is told each round (the server adds its site index, Flower the round)."""
    float_shapes = [e.shape for e in layout.entries if e.dtype == FLOAT]
    return RoundSettings(
        preset, run.rounds, run.round_offset, run.views, run.seed,
        warmup_rounds=run.warmup_rounds, decay_rounds=run.decay_rounds,
        dp=run.dp, dp_noise_multiplier=run.dp_noise_multiplier, dp_clip_norm=run.dp_clip_norm, dp_delta=run.dp_delta,
        codec=run.codec, codec_shapes=shapes_text(float_shapes) if "lowrank" in run.codec else "",
    ).shared_config()  # fmt: skip


def wait_for_sites(grid: Grid, expected: int, timeout: float) -> list[int]:
    """Block until `expected` SuperNodes are connected (the federation file's `clients`); their node ids."""
    deadline = time.monotonic() + timeout
    while len(nodes := list(grid.get_node_ids())) < expected:
        if time.monotonic() > deadline:
            raise RuntimeError(f"only {len(nodes)} of {expected} sites connected within {timeout:.0f} s")
        time.sleep(0.2)
    log.info("%d sites connected", len(nodes))
    return nodes


def initial_state(run: RunSettings, preset) -> tuple[dict, dict]:
    """(the weights round 1 starts from, where their ViT came from): the checkpoint a resumed run
    continues from, else a new model (with the pretrained ViT when one was given). A resumed run's
    privacy accountant is in its checkpoint's sidecar (`resumed_ledger`)."""
    from shared.engine.checkpoint import load_checkpoint
    from shared.nerf.build import build_model
    from shared.nerf.vit import PROVENANCE_KEYS, weights_provenance

    if run.resume_from:
        state, sidecar = load_checkpoint(Path(run.resume_from))
        return state, {k: sidecar.get(k) for k in PROVENANCE_KEYS}
    model, report = build_model(preset, Path(run.vit_weights) if run.vit_weights else None, run.seed)
    return model.state_dict(), weights_provenance(report)


def resumed_ledger(run: RunSettings) -> dict | None:
    """The accountant's state in the checkpoint a resumed run goes on from (None: a new run, or no DP)."""
    if not (run.resume_from and run.privacy().on):
        return None
    import json

    sidecar = json.loads(Path(run.resume_from).with_suffix(".json").read_text())
    if "privacy" not in sidecar:
        raise RuntimeError(f"{run.resume_from}: its sidecar holds no privacy accountant to resume a DP run with")
    return sidecar["privacy"]


@app.main()
def main(grid: Grid, context: Context) -> None:
    from server.round_log import RoundLog
    from shared.base.files import atomic_write_json
    from shared.config.presets import get_preset

    # Flower's SuperExec starts this process; a hard-killed `server` takes the SuperLink and the
    # SuperExec with it, and without this the ServerApp would be left running on its own
    die_with_parent()
    run = RunSettings.from_config(dict(context.run_config))
    run_dir, preset, offset = Path(run.run_dir), get_preset(run.preset), run.round_offset
    state, provenance = initial_state(run, preset)
    layout = Layout.of(state)
    # a reply with more objects than the packed model's chunks is not fetched (server/grid.py); SecAgg+'s
    # masked update is one record, so the same cap holds there
    cap = objects_for(layout.pack(state))
    nodes = wait_for_sites(grid, run.clients, run.round_timeout)
    round_config = round_settings(run, preset.name, layout)
    strategy = build_strategy(run, layout, state, round_config, resumed_ledger(run))
    strategy.site_indices = {node: i for i, node in enumerate(sorted(nodes))}
    book = RoundLog(
        run_dir,
        preset,
        offset,
        strategy,
        eval_every=run.eval_every,
        eval_data=[Path(p) for p in run.eval_data],
        views=run.views,
        provenance=provenance,
    )
    polling = PollingGrid(grid, max_objects=cap)
    if isinstance(strategy, SecureFedAvg):
        strategy.after_round = book.after_round
        run_secure(polling, context, strategy, run.rounds - offset, run.round_timeout)
        atomic_write_json(run_dir / "finished.json", {"rounds": run.rounds})
        return
    try:
        strategy.start(
            grid=polling,
            initial_arrays=array_record(layout, state),
            num_rounds=run.rounds - offset,
            timeout=run.round_timeout,
            train_config=ConfigRecord(dict(round_config)),
            evaluate_fn=book.after_round,
        )
    except PrivacyBudgetExhausted as e:  # before a round: the rounds so far are checkpointed
        log.warning("stopping: %s", e)
        atomic_write_json(run_dir / "finished.json", {"rounds": book.last_round, "stopped": str(e)})
        return
    atomic_write_json(run_dir / "finished.json", {"rounds": run.rounds})
