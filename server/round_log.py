"""What the server keeps after every round: a checkpoint, a metrics line, evaluation results."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

from flwr.app import ArrayRecord, MetricRecord

from server.wire_log import round_traffic
from shared.config.presets import Preset
from shared.engine.checkpoint import save_checkpoint
from shared.engine.events import EventLog

log = logging.getLogger("fedgrasp.server")


class RoundLog:
    """`evaluate_fn` of the strategy: Flower calls it with the global weights at round 0 and after
    every round (`server_round` counts from 1 in this run; `offset` rounds ran before a resume)."""

    def __init__(
        self,
        run_dir: Path,
        preset: Preset,
        offset: int,
        strategy,
        eval_every: int,
        eval_data: list[Path],
        views: int,
        provenance: dict,
    ):
        self.run_dir, self.preset, self.offset, self.strategy = run_dir, preset, offset, strategy
        self.eval_every, self.eval_data, self.views = eval_every, eval_data, views
        self.provenance = provenance  # where the initial ViT weights came from (shared.nerf.vit.weights_provenance)
        (run_dir / "rounds").mkdir(parents=True, exist_ok=True)
        self.events = EventLog(run_dir, resumed_at=offset)  # TensorBoard, from the metrics lines
        self.last_round = offset  # the newest round checkpointed
        self.wire_offset = 0  # where the next round's requests start in the proxy's access log

    def after_round(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        global_round = server_round + self.offset
        if server_round == 0 and self.offset > 0:
            return None  # the resumed-from checkpoint is already on disk
        info = self.strategy.rounds.get(server_round, {})
        clients = info.get("clients", [])
        import torch

        flat = {k: v.numpy() for k, v in arrays.items()}
        state = {k: torch.from_numpy(v.copy()) for k, v in self.strategy.layout.unpack(flat).items()}
        sidecar = {
            "kind": "mvnerf",
            "nerf": self.preset.nerf.to_dict(),
            "preset": self.preset.name,
            "views": self.views,
            "round": global_round,
            "clients": [c["node"] for c in clients if c["status"] == "accepted"],
            "examples": sum(int(c["weight"]) for c in clients if c["status"] == "accepted"),
            **self.provenance,
        }
        line = {
            "round": global_round,
            "clients": clients,
            "round_seconds": time.time() - info["started"] if "started" in info else 0.0,
            "bytes_sent": info.get("sent_bytes", 0),
            "bytes_received": info.get("received_bytes", 0),
            "started_at": info.get("started"),
            "replies_at": info.get("replies_at"),
            **({"secure": True} if info.get("secure") else {}),  # SecAgg+: the server saw only the sum
        }
        if "started" in info and "replies_at" in info:  # what crossed the proxy in the round, as it counted
            log_path = self.run_dir / "proxy" / "access.log"
            wire, self.wire_offset = round_traffic(log_path, info["started"], info["replies_at"], self.wire_offset)
            if wire is not None:
                line["wire"] = wire
        if "privacy" in info:  # the ε spent so far (server/privacy.py); the accountant goes to the sidecar
            line["privacy"] = {k: v for k, v in info["privacy"].items() if k != "accountant"}
            sidecar["privacy"] = info["privacy"]["accountant"]
        elif server_round == 0 and getattr(self.strategy, "ledger", None) is not None:
            sidecar["privacy"] = self.strategy.ledger.state()  # nothing spent yet
        if self.eval_data and self.eval_every and server_round > 0 and global_round % self.eval_every == 0:
            line["nvs"] = self._evaluate(state, global_round)
        # the line first, then the checkpoint (its sidecar last): a round whose sidecar exists has its line
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
            f.flush()
            os.fsync(f.fileno())
        round_events(self.events, line)
        save_checkpoint(self.run_dir / "rounds" / f"round-{global_round:04d}", state, sidecar)
        self.last_round = global_round
        log.info("round %d: checkpoint and metrics written", global_round)
        return MetricRecord({"round": global_round})

    def _evaluate(self, state, global_round: int) -> dict:
        import torch

        from shared.nerf.evaluate import evaluate_dataset, summarise
        from shared.nerf.model import MVNeRF

        model = MVNeRF(self.preset.nerf)
        model.load_state_dict(state)
        scores = []
        with torch.no_grad():
            for path in self.eval_data:
                shown = lambda scenario, image: self.events.image(f"nvs/{scenario}", global_round, image)  # noqa: E731
                scores += evaluate_dataset(model, path, self.views, torch.device("cpu"), None, on_first=shown)
        return summarise(scores, "not computed during federated training")


def round_events(events: EventLog, line: dict) -> None:
    """A round's metrics line as TensorBoard scalars: per site (by its site index, else node id) its
    loss, example weight and whether it was accepted; per round the counts by status, bytes, seconds
    and the novel-view scores when evaluated. Flushed: a watcher sees each round as it ends."""
    at = int(line["round"])
    statuses = [c["status"] for c in line["clients"]]
    events.scalars(at, {f"sites/{s.replace(' ', '_')}": statuses.count(s) for s in set(statuses)}, prefix="round/")
    for c in line["clients"]:
        metrics = c.get("metrics", {})
        name = f"site{metrics['site-index']}" if "site-index" in metrics else str(c["node"])
        site = {"accepted": float(c["status"] == "accepted"), "weight": c.get("weight", 0)}
        events.scalars(at, {**site, **{k: metrics[k] for k in ("loss", "train-seconds") if k in metrics}}, f"{name}/")
    kept = ("round_seconds", "bytes_sent", "bytes_received", "nvs")
    events.scalars(at, {k: line[k] for k in kept if k in line}, prefix="round/")
    if "wire" in line:
        events.scalars(at, {k: line["wire"][k] for k in ("uploaded", "downloaded")}, prefix="wire/")
    if "privacy" in line and line["privacy"]["epsilon"] is not None:
        events.scalars(
            at, {"epsilon": line["privacy"]["epsilon"], "noise_std": line["privacy"]["noise_std"]}, "privacy/"
        )
    events.flush()
