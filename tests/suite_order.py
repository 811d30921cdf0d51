"""How `make test` spreads the suite over the cores: one pytest-xdist worker per core, each pinned to its own
core(s), and the test files handed out longest first.

Two torch processes that share cores run 5-30x slower (their threads fight), so each worker is pinned to its
share of the usable cores before anything imports torch; the processes a test starts inherit the pin, and the
code sizes its thread pools from the affinity it finds. Whole files go to one worker (`--dist loadfile`), so a
module's fixtures are built once. The order is longest processing time first: the files' seconds on one core
(`suite_durations.json`, from `docs/results/scale/suite-durations-1core.txt`), unknown files last, so the
end-to-end comparison starts at once instead of last.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

DURATIONS = Path(__file__).with_name("suite_durations.json")


def file_seconds(path: Path = DURATIONS) -> dict[str, float]:
    """Seconds per test file (its path from the repository root, as pytest names it) on one core."""
    try:
        return {str(k): float(v) for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError, AttributeError):
        return {}  # the order only balances the workers: without the file, pytest's own order


def longest_files_first(nodeids: Sequence[str], seconds: dict[str, float]) -> list[int]:
    """Indices of `nodeids` ordered by their file's seconds, longest first; within a file, and among files of
    equal (or unknown) seconds, the order they came in."""
    first_seen: dict[str, int] = {}
    for i, nodeid in enumerate(nodeids):
        first_seen.setdefault(nodeid.split("::")[0], i)

    def key(i: int) -> tuple[float, int, int]:
        file = nodeids[i].split("::")[0]
        return (-seconds.get(file, 0.0), first_seen[file], i)

    return sorted(range(len(nodeids)), key=key)


def worker_cores(worker: str, workers: int, cores: Sequence[int]) -> set[int]:
    """The cores xdist worker `worker` ("gw0", "gw1", ...) of `workers` runs on: every workers-th usable core
    from its index; a worker of more than there are cores shares one with another."""
    index = int(worker.removeprefix("gw"))
    cores = sorted(cores)
    if workers >= len(cores):
        return {cores[index % len(cores)]}
    return set(cores[index::workers])


def pin_this_worker() -> set[int] | None:
    """Pin this process to its worker's cores and size the thread pools to them (None: not an xdist worker)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not worker:
        return None
    mine = worker_cores(worker, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")), os.sched_getaffinity(0))
    os.sched_setaffinity(0, mine)
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(len(mine))
    return mine
