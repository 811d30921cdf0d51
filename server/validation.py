"""Checking client updates before they are averaged, and the example-weighted average itself."""

from __future__ import annotations

import numpy as np


def update_problem(reference: dict[str, np.ndarray], update: dict[str, np.ndarray]) -> str | None:
    """Why `update` cannot be aggregated with weights shaped like `reference` (None if it can)."""
    missing = sorted(set(reference) - set(update))
    extra = sorted(set(update) - set(reference))
    if missing or extra:
        return f"keys differ from the global model (missing {missing[:3]}, unexpected {extra[:3]})"
    for key, ref in reference.items():
        arr = update[key]
        if arr.shape != ref.shape:
            return f"{key}: shape {tuple(arr.shape)}, expected {tuple(ref.shape)}"
        if arr.dtype != ref.dtype:
            return f"{key}: dtype {arr.dtype}, expected {ref.dtype}"
        if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
            return f"{key}: not finite (NaN or inf)"
    return None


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
        out[key] = np.asarray(acc if np.issubdtype(ref.dtype, np.floating) else np.rint(acc), dtype=ref.dtype)
    return out
