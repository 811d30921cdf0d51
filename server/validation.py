"""Checking a site's reply field by field before it is aggregated (server/aggregation.py)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shared.federation.packing import Layout

REQUIRED_METRICS = ("num-examples", "loss")
# what a site's reply may report (client/round.py, client/app.py); the round log keeps these alone,
# under each site's "metrics", so a site cannot overwrite the log's own fields (node, status, ...)
SITE_METRICS = frozenset(
    {
        *REQUIRED_METRICS,
        "steps",
        "train-seconds",
        "step-seconds",
        "threads",
        "data-share",
        "site-index",
        "sampling-seed",
        "trained-at",
        "worker",
        "client-seconds",
        "process-started-at",
        "entered-at",
        "left-at",
        "secure",  # the reply went through SecAgg+ (client/secure.py)
    }
)


def site_metrics(metrics: dict) -> tuple[dict, list[str]]:
    """(the metrics the round log keeps, the names it ignores: at most 8, each cut to 40 characters)."""
    kept = {k: v for k, v in metrics.items() if k in SITE_METRICS}
    return kept, sorted(str(k)[:40] for k in metrics if k not in SITE_METRICS)[:8]


REASON_CHARACTERS = 200  # a reason a site's reply can influence is cut to this in logs and the round log


def short(text: object, limit: int = REASON_CHARACTERS) -> str:
    """`text` on one line, cut to `limit` characters, with every character that does not print (ESC
    and the terminal sequences it starts, BEL, bidirectional overrides) written as its escape: what a
    site sends must not flood, forge or repaint log lines."""
    words = " ".join(str(text).split())
    line = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in words)
    return line if len(line) <= limit else line[: limit - 3] + "..."


def metrics_problem(metrics: dict) -> str | None:
    """Why a site's reply metrics cannot be used (None if they can): `num-examples` must be a
    positive integer, `loss` a finite number, and every other metric one finite number (a list,
    string or bytes is refused: the round log keeps scalars only)."""
    for key in REQUIRED_METRICS:
        if key not in metrics:
            return f"metrics lack {short(key, 40)!r}"
    n = metrics["num-examples"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        return short(f"num-examples must be a positive integer, got {n!r}")
    for key, value in metrics.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return short(f"metric {str(key)[:40]!r} is not one number: {type(value).__name__}")
        if not math.isfinite(value):
            return short(f"metric {str(key)[:40]!r} is not finite: {value!r}")
    return None


def reply_problem(
    layout: Layout, reference: dict[str, np.ndarray], packed: dict | None, metrics: dict | None
) -> tuple[dict[str, np.ndarray], str | None]:
    """A site's reply (its packed arrays and metrics; None where the record is missing) checked
    field by field: (the unpacked update, None) when it can be averaged, else ({}, why not)."""
    if packed is None or metrics is None:
        return {}, "reply lacks its arrays or metrics record"
    problem = layout.problem(packed) or metrics_problem(metrics)
    if problem is not None:
        return {}, problem
    update = layout.unpack(packed)
    problem = update_problem(reference, update)
    return (update, None) if problem is None else ({}, problem)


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
