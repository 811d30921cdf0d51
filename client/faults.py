"""Misbehaving sites and round-trip stamps for the tests and the benchmarks: one Flower mod around
the ClientApp, installed only when `client`'s environment sets `FEDGRASP_TEST_FAULTS` (the
ClientApp's process inherits it through the SuperNode), so the product's round reads as what it is.

`FEDGRASP_TEST_FAULTS` holds space-separated words:

- `hang`: the site never answers (the server's round timeout must drop it);
- `nan`: the reply's floating-point weights are all NaN (the server must reject it);
- `record=DIR`: a copy of every reply's packed weights, `DIR/round-NNNN-NODE.safetensors` and a
  `.json` with the round and `num-examples` (tests check the server's average against them);
- `stamps`: the reply's metrics gain wall-clock stamps (`process-started-at`, `entered-at`,
  `left-at`) for the round-overhead breakdown of `tests/bench/bench_federation.py`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import cast

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord

ENV = "FEDGRASP_TEST_FAULTS"
FAULTS = ("hang", "nan", "record", "stamps")

Next = Callable[[Message, Context], Message]


def parse(text: str) -> dict[str, str]:
    """The words of `FEDGRASP_TEST_FAULTS` as {name: value} (value "" for a bare word)."""
    words = dict((w.split("=", 1) + [""])[:2] for w in text.split())
    unknown = sorted(set(words) - set(FAULTS))
    if unknown:
        raise ValueError(f"{ENV}: unknown {', '.join(unknown)}; known: {', '.join(FAULTS)}")
    return words


def requested_mods() -> list[Callable[[Message, Context, Next], Message]]:
    """The mods this process's environment asks for: none, or the one mod below."""
    text = os.environ.get(ENV, "")
    return [faults_mod(parse(text))] if text.strip() else []


def faults_mod(faults: dict[str, str]) -> Callable[[Message, Context, Next], Message]:
    def mod(msg: Message, context: Context, call_next: Next) -> Message:
        entered = time.time()
        if "hang" in faults:
            time.sleep(10**6)
        reply = call_next(msg, context)
        if not reply.has_content() or "arrays" not in reply.content.array_records:
            return reply
        arrays = cast(ArrayRecord, reply.content["arrays"])
        if "nan" in faults:
            arrays = ArrayRecord({k: Array(_nan(v.numpy())) for k, v in arrays.items()})
            reply.content["arrays"] = arrays
        if faults.get("record"):
            _record(Path(faults["record"]), msg, context, arrays, cast(MetricRecord, reply.content["metrics"]))
        if "stamps" in faults:
            metrics = cast(MetricRecord, reply.content["metrics"])
            reply.content["metrics"] = MetricRecord(
                {**metrics, "process-started-at": process_started_at(), "entered-at": entered, "left-at": time.time()}
            )
        return reply

    return mod


def _nan(a: np.ndarray) -> np.ndarray:
    return np.full_like(a, np.nan) if np.issubdtype(a.dtype, np.floating) else a


def _record(folder: Path, msg: Message, context: Context, arrays: ArrayRecord, metrics: MetricRecord) -> None:
    from safetensors.numpy import save_file

    config = dict(cast(ConfigRecord, msg.content["config"]))
    global_round = int(str(config["server-round"])) + int(str(config.get("round-offset", 0)))
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"round-{global_round:04d}-{context.node_id}"
    save_file({k: np.ascontiguousarray(v.numpy()) for k, v in arrays.items()}, str(stem) + ".safetensors")
    stem.with_suffix(".json").write_text(json.dumps({"round": global_round, "num-examples": metrics["num-examples"]}))


def process_started_at() -> float:
    """Wall-clock start of the current process (Linux /proc), which tells Flower's per-message
    ClientApp process start from the app's own work; now, where /proc is not there."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # field 22 of stat(5), counted after the command name
        with open("/proc/stat") as f:
            boot = next(int(line.split()[1]) for line in f if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return time.time()
