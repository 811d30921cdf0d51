"""How many threads a site's training may use: the machine's cores shared among the sites that
run on it. Co-located sites that each use every core oversubscribe them; measured on 2 cores,
two tiny `train-nerf` runs at once took 0.36 s per step with 2 threads each and 0.08 s with 1
(one alone, 2 threads: 0.05 s)."""

from __future__ import annotations

import os
from pathlib import Path

SUPERNODE = "flower-supernode"  # one per site: `client` runs exactly one


def machine_cores() -> int:
    """The cores this process may run on (its CPU affinity), else os.cpu_count()."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def co_located_sites(proc: Path = Path("/proc")) -> int:
    """The site processes running on this machine now: the `flower-supernode` processes in /proc
    (at least 1; 1 where /proc cannot be read)."""
    count = 0
    try:
        entries = list(proc.iterdir())
    except OSError:
        return 1
    for entry in entries:
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if any(Path(a.decode(errors="replace")).name == SUPERNODE for a in argv[:2]):
            count += 1
    return max(1, count)


def site_threads(requested: int, cores: int | None = None, sites: int | None = None) -> int:
    """`requested` if positive (`client --threads`), else the cores divided among the co-located sites."""
    if requested > 0:
        return requested
    cores = machine_cores() if cores is None else cores
    sites = co_located_sites() if sites is None else sites
    return max(1, cores // max(1, sites))
