"""When this process started, in wall-clock seconds: the round-overhead benchmark uses it to
tell Flower's per-message ClientApp process start from the app's own work."""

from __future__ import annotations

import os
import time


def process_started_at() -> float:
    """Wall-clock start of the current process (Linux /proc); now, where /proc is not there."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # field 22 of stat(5), counted after the command name
        with open("/proc/stat") as f:
            boot = next(int(line.split()[1]) for line in f if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return time.time()
