"""Secure aggregation: the server learns only the sum of the sites' updates (`secure_aggregation =
true` in the federation file), through Flower 1.42's own SecAgg+ (`SecAggPlusWorkflow`, with
`secaggplus_mod` on the sites: client/secure.py).

In Flower 1.42, SecAgg+ exists only for the legacy strategy API: a `LegacyContext`, a
`flwr.server.strategy` strategy and FitIns / FitRes messages, driven by `DefaultWorkflow`. So a
secure run takes that path through the same ServerApp: `SecureFedAvg` is legacy FedAvg that gives
each site its config (site index, round, the names of the packed groups), and feeds the same round
log (checkpoints, metrics lines) as the plain path. The workflow hands `aggregate_fit` every reply
with the one unmasked sum in place of its weights; `aggregate_fit` checks that it never sees two
different update vectors and notes it in the round's line (`"secure": true`).

What changes when the server cannot see an update: nothing per site can be checked or screened
here, so each site checks its own before masking it (finite, inside SecAgg+'s clipping range of
+-8; client/secure.py), and robust aggregators are refused (the federation file says so). SecAgg+
quantises weighted weights in [-8, 8] to 2**22 levels; FedAvg's example weights need a bound known
in advance (`max_weight`): with `expected_examples` stated, a site counts for min(examples,
expected_examples) and that is the bound; without it every site counts once, which is FedAvg
whenever the sites train equally many scenes a round (this project's federations do). The weight a
site declares is checked against that rule (`weight_problem`); the factor it masked cannot be seen,
only its effect, which the clipping range bounds (`aggregate_problems`). Integer
buffers (BatchNorm's step counters) are not aggregated: they stay the server's. The cost per round
is in `make bench` (tests/bench/bench_secure_aggregation.py).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from flwr.common import FitIns, Parameters, ndarrays_to_parameters, parameters_to_ndarrays
from flwr.server.strategy import FedAvg as LegacyFedAvg

from server.validation import metrics_problem, short, site_metrics
from shared.federation.packing import Layout, packed_record

log = logging.getLogger(__name__)
CLIP_RANGE = (
    8.0  # SecAgg+'s clipping range (flwr's default, client/secure.py clips to it): a weighted mean stays inside
)
SHARES = 1.0  # every site sends a share of its keys to every other (SecAgg+'s `num_shares` as a fraction)
THRESHOLD = 0.6  # shares needed to reconstruct a dropped site's masks (SecAgg+'s reconstruction threshold)


class SecureFedAvg(LegacyFedAvg):
    """Legacy FedAvg for SecAgg+, keeping the figures `server.round_log.RoundLog` reads (`rounds`, `layout`)."""

    def __init__(self, layout: Layout, packed: dict[str, np.ndarray], config: dict, weight_cap: int, **kwargs):
        self.layout, self.config, self.weight_cap = layout, config, weight_cap
        self.keys = list(packed)
        self.floats = [k for k in self.keys if np.issubdtype(packed[k].dtype, np.floating)]
        self.fixed = {k: v for k, v in packed.items() if k not in self.floats}  # integer buffers: the server's
        self.dtypes = {k: packed[k].dtype for k in self.floats}  # SecAgg+ hands the sum back in float64
        self.rounds: dict[int, dict] = {}
        self.site_indices: dict[int, int] = {}
        self.after_round: Callable[[int, Any], Any] | None = None  # RoundLog.after_round, set once the log exists
        super().__init__(initial_parameters=ndarrays_to_parameters([packed[k] for k in self.floats]), **kwargs)

    def packed(self, parameters: Parameters) -> dict[str, np.ndarray]:
        arrays = parameters_to_ndarrays(parameters)
        return {**self.fixed, **{k: a.astype(self.dtypes[k]) for k, a in zip(self.floats, arrays, strict=True)}}

    def configure_fit(self, server_round, parameters, client_manager):
        chosen = super().configure_fit(server_round, parameters, client_manager)
        whole = self.packed(parameters)
        sendable = ndarrays_to_parameters([whole[k] for k in self.keys])
        out = []
        for proxy, _ in chosen:
            index = self.site_indices.setdefault(proxy.node_id, len(self.site_indices))
            config = {
                **self.config,
                "server-round": server_round,
                "site-index": index,
                "packed-keys": ",".join(self.keys),
                "secure-weight-cap": self.weight_cap,
            }
            out.append((proxy, FitIns(sendable, config)))
        self.rounds[server_round] = {
            "started": time.time(),
            "sent_bytes": sum(len(t) for t in sendable.tensors) * len(out),
            "sent_to": [proxy.node_id for proxy, _ in out],
        }
        return out

    def aggregate_fit(self, server_round, results, failures):
        info = self.rounds.setdefault(server_round, {"started": time.time(), "sent_bytes": 0})
        sums = {tuple(fit.parameters.tensors) for _, fit in results}
        if len(sums) > 1:  # SecAgg+ puts the one unmasked sum in every reply
            raise RuntimeError(f"round {server_round}: the server saw {len(sums)} different update vectors")
        clients, problems = [], []
        for proxy, fit in results:
            metrics = dict(fit.metrics)
            problem = metrics_problem(metrics) or weight_problem(fit.num_examples, metrics, self.weight_cap)
            if problem is not None:  # the plain path's checks; one bad reply spoils the sum it is in
                problems.append(f"node {proxy.node_id}: {problem}")
                clients.append({"node": proxy.node_id, "status": "rejected", "reason": problem})
                continue
            kept, ignored = site_metrics(metrics)
            entry = {"node": proxy.node_id, "status": "accepted", "metrics": kept, "weight": fit.num_examples}
            clients.append({**entry, **({"ignored": ignored} if ignored else {})})
        answered = {c["node"] for c in clients}
        clients += [{"node": n, "status": "failed"} for n in info.get("sent_to", []) if n not in answered]
        info.update(clients=clients, received_bytes=0, replies_at=time.time(), secure=True)
        if not results:
            return None, {}
        if not problems:
            problems = aggregate_problems(parameters_to_ndarrays(results[0][1].parameters))
        if problems:  # keep the round's old weights: the sum cannot be taken apart to drop one site
            for c in clients:
                if c["status"] == "accepted":
                    c.update(status="rejected", reason="the round's secure aggregate was refused")
            info["refused"] = short("; ".join(problems))
            log.warning("round %d: refused the secure aggregate: %s", server_round, info["refused"])
            return None, {}
        losses = [(float(fit.metrics["loss"]), fit.num_examples) for _, fit in results]
        loss = sum(x * n for x, n in losses) / max(1, sum(n for _, n in losses))
        return results[0][1].parameters, {"loss": loss}

    def evaluate(self, server_round, parameters):
        if server_round > 0 and "clients" not in self.rounds.get(server_round, {}):
            # the workflow halts a round it cannot complete and goes on with the old weights: we do not
            raise RuntimeError(
                f"round {server_round}: secure aggregation halted (too few sites completed SecAgg+; see the log above)"
            )
        if self.after_round is not None:
            self.after_round(server_round, packed_record(self.packed(parameters)))
        return None


def weight_problem(weight: object, metrics: dict, cap: int) -> str | None:
    """Why a site's SecAgg+ weight (its FitRes `num_examples`, the factor it says it masked its update
    with) is not the one it was told to use (None if it is): min(its num-examples, the cap), or 1
    without a cap (client/secure.py). A larger one would own the round's mean and loss, and the
    aggregate alone does not show it (a weighted mean of clipped values stays inside the range)."""
    expected = min(int(metrics["num-examples"]), cap) if cap else 1
    if isinstance(weight, bool) or not isinstance(weight, int) or weight != expected:
        return (
            f"its secure weight {short(weight, 40)} is not {expected}: min(num-examples, the cap {cap}), or 1 uncapped"
        )
    return None


def aggregate_problems(arrays: list[np.ndarray]) -> list[str]:
    """Why an unmasked aggregate cannot be the new global model: it must be finite and, as a weighted
    mean of values each site clipped to the clipping range, inside it (a site's weight factor of 0 or
    a tiny one, SecAgg+'s division, breaks both). A quantisation step of slack is allowed."""
    slack = 2 * CLIP_RANGE / 2**22
    for k, a in enumerate(arrays):
        if not np.all(np.isfinite(a)):
            return [f"aggregate array {k} is not finite"]
        if a.size and float(np.max(np.abs(a))) > CLIP_RANGE + slack:
            return [f"aggregate array {k} reaches {float(np.max(np.abs(a))):.3g}, outside the clipping range"]
    return []


def run_secure(grid, context, strategy: SecureFedAvg, rounds: int, timeout: float) -> None:
    """The federation's rounds under SecAgg+, through Flower's DefaultWorkflow."""
    from flwr.server import LegacyContext, ServerConfig
    from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow

    max_weight = float(strategy.weight_cap or 1)
    workflow = DefaultWorkflow(
        fit_workflow=SecAggPlusWorkflow(SHARES, THRESHOLD, max_weight=max_weight, timeout=timeout)
    )
    workflow(
        grid, LegacyContext(context, config=ServerConfig(num_rounds=rounds, round_timeout=timeout), strategy=strategy)
    )
