"""Misbehaving sites and round-trip stamps for the tests and the benchmarks, switched on only by
`client`'s environment variable `FEDGRASP_TEST_FAULTS` (the ClientApp's process inherits it
through the SuperNode), so the product's round reads as what it is: a Flower mod for a site that
never answers, and `faulty_reply` for the rest, applied to the packed weights that both the plain
and the secure-aggregation path send.

`FEDGRASP_TEST_FAULTS` holds space-separated words:

- `hang`: the site never answers (the server's round timeout must drop it);
- `nan`: the reply's floating-point weights are all NaN (the server must reject it);
- `record=DIR` (an absolute path): a copy of every reply's packed weights (one array per dtype,
  `shared.federation.packing`), `DIR/round-NNNN-NODE.safetensors` and a `.json` with the round and
  `num-examples` (tests check the server's average against them);
- `stamps`: the reply's metrics gain wall-clock stamps (`process-started-at`, `entered-at`,
  `left-at`) for the round-overhead breakdown of `tests/bench/bench_federation.py`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from flwr.app import Context, Message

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


def requested() -> dict[str, str]:
    """What this process's environment asks for ({} in the product)."""
    return parse(os.environ.get(ENV, ""))


def requested_mods() -> list[Callable[[Message, Context, Next], Message]]:
    """The ClientApp's test mods: a site that never answers, when asked for."""
    return [hang_mod] if "hang" in requested() else []


def hang_mod(msg: Message, context: Context, call_next: Next) -> Message:
    """A site that never answers: the server's round timeout must drop it."""
    time.sleep(10**6)
    return call_next(msg, context)


def faulty_reply(
    faults: dict[str, str],
    global_round: int,
    node_id: int,
    packed: dict[str, np.ndarray],
    metrics: dict,
    entered: float,
) -> tuple[dict[str, np.ndarray], dict]:
    """The round's reply as `faults` make it (the reply itself when there are none). It acts on the
    packed weights both the plain and the secure-aggregation path send (client/app.py's run_round)."""
    if "nan" in faults:
        packed = {k: _nan(v) for k, v in packed.items()}
    if faults.get("record"):
        _record(Path(faults["record"]), global_round, node_id, packed, int(metrics["num-examples"]))
    if "stamps" in faults:
        metrics = {**metrics, "process-started-at": process_started_at(), "entered-at": entered, "left-at": time.time()}
    return packed, metrics


def _nan(a: np.ndarray) -> np.ndarray:
    return np.full_like(a, np.nan) if np.issubdtype(a.dtype, np.floating) else a


def _record(folder: Path, global_round: int, node_id: int, packed: dict[str, np.ndarray], examples: int) -> None:
    from safetensors.numpy import save_file

    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"round-{global_round:04d}-{node_id}"
    save_file({k: np.ascontiguousarray(v) for k, v in packed.items()}, str(stem) + ".safetensors")
    stem.with_suffix(".json").write_text(json.dumps({"round": global_round, "num-examples": examples}))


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
