"""How the server combines the round's checked updates: each site's weight capped, updates far from
the global model screened out, then FedAvg (the thesis's) or one of Flower's robust aggregators.

A site says how many examples it trained on and the average weighs it by that, so one site could
claim 2**62 and own the average. Two caps, both no-ops for honest sites: a claim above the
federation's `expected_examples` (when the file states it) counts as that many, and no claim counts
for more than `weight_cap` times the round's lower median claim (the lower of the middle two, so
that with two sites the honest one sets the scale). Screening: an update whose L2 distance from
the global model exceeds `screen_distance` times the round's lower-median distance is rejected
(an honest site's one local epoch moves the model about as far as another's).

`aggregation` picks what combines the survivors: "fedavg" (example-weighted mean), or Flower 1.42's
own "median" (FedMedian), "trimmed-mean" (FedTrimmedAvg, `trim_fraction` cut from each end),
"krum", "multi-krum" (`malicious_sites` = f; multi-krum averages the n - f best) and "bulyan", given
the checked, unpacked updates with their capped weights; integer arrays come back rounded to their
dtype.
"""

from __future__ import annotations

import statistics
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from flwr.app import Message

    from shared.federation.file import Aggregation


class Aggregator:
    """The federation file's aggregation settings (shared.federation.file.Aggregation), applied to a round."""

    def __init__(self, settings: Aggregation):
        self.settings = settings

    def weights(self, claims: list[int]) -> list[int]:
        """Each site's weight: its claimed example count, capped."""
        if not claims:
            return []
        cap = statistics.median_low(claims) * self.settings.weight_cap
        out = []
        for n in claims:
            if self.settings.expected_examples:
                n = min(n, self.settings.expected_examples)
            if self.settings.weight_cap:
                n = min(n, int(cap))
            out.append(max(1, n))
        return out

    def far_updates(self, reference: dict[str, np.ndarray], updates: list[dict[str, np.ndarray]]) -> list[float]:
        """Each update's distance from the global model over its own round's lower median (0 when off)."""
        distances = [distance(reference, u) for u in updates]
        if not self.settings.screen_distance or not distances:
            return [0.0] * len(updates)
        scale = statistics.median_low(distances)
        return [d / scale if scale > 0 else (0.0 if d == 0 else float("inf")) for d in distances]

    def combine(self, updates: list[dict[str, np.ndarray]], weights: list[int], replies: list[Message]):
        """The aggregate of `updates` (for Flower's aggregators, their replies' records are replaced by them)."""
        if self.settings.method == "fedavg":
            return weighted_average(list(zip(updates, weights, strict=True)))
        from flwr.app import Array, ArrayRecord, MetricRecord, RecordDict

        for msg, update, n in zip(replies, updates, weights, strict=True):
            msg.content = RecordDict(
                {
                    "arrays": ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in update.items()}),
                    "metrics": MetricRecord({"num-examples": n}),
                }
            )
        arrays, _ = self.flower_strategy(len(replies)).aggregate_train(0, replies)
        if arrays is None:
            raise RuntimeError(f"{self.settings.method}: Flower's aggregator returned nothing")
        return {k: as_dtype(arrays[k].numpy(), updates[0][k].dtype) for k in updates[0]}

    def flower_strategy(self, n: int):
        from flwr.serverapp import strategy

        common: dict = {"min_train_nodes": 1, "min_available_nodes": 1}
        if self.settings.method == "median":
            return strategy.FedMedian(**common)
        if self.settings.method == "trimmed-mean":
            return strategy.FedTrimmedAvg(beta=self.settings.trim_fraction, **common)
        if self.settings.method == "krum":
            return strategy.Krum(num_malicious_nodes=self.settings.malicious_sites, **common)
        if self.settings.method == "multi-krum":
            return strategy.MultiKrum(
                num_malicious_nodes=self.settings.malicious_sites,
                num_nodes_to_select=n - self.settings.malicious_sites,
                **common,
            )
        return strategy.Bulyan(num_malicious_nodes=self.settings.malicious_sites, **common)


def distance(reference: dict[str, np.ndarray], update: dict[str, np.ndarray]) -> float:
    """L2 distance over the floating-point arrays (float64, so 3e38 squared does not overflow)."""
    total = 0.0
    for key, ref in reference.items():
        if np.issubdtype(ref.dtype, np.floating):
            total += float(np.sum((update[key].astype(np.float64) - ref.astype(np.float64)) ** 2))
    return float(np.sqrt(total))


def as_dtype(array: np.ndarray, dtype: np.dtype) -> np.ndarray:
    return np.asarray(array if np.issubdtype(dtype, np.floating) else np.rint(array), dtype=dtype)


def weighted_average(updates: list[tuple[dict[str, np.ndarray], int]]) -> dict[str, np.ndarray]:
    """FedAvg: every array averaged with weights proportional to the clients' example counts.

    Integer arrays (e.g. BatchNorm's batch counters) are averaged in float64 and rounded back.
    """
    if not updates:
        raise ValueError("no updates to average")
    total = float(sum(n for _, n in updates))
    if total <= 0:
        raise ValueError("updates carry no examples")
    out = {}
    for key, ref in updates[0][0].items():
        acc = np.asarray(sum(arrays[key].astype(np.float64) * (n / total) for arrays, n in updates))
        out[key] = as_dtype(acc, ref.dtype)
    return out
