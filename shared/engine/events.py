"""TensorBoard event files beside a run's `metrics.jsonl`, written from the same lines.

`tensorboard --logdir RUN_DIR` then shows every run under it (a comparison: one per backbone,
the federations' rounds, the grasp readouts). One source: whatever writes a metrics line hands
the same dict here, so the two cannot disagree.

Resuming: a run resumed at step S drops its metrics lines after S, and the events it wrote
after S must not count twice either. Event files are append-only, so the writer is opened with
`purge_step = S + 1`: TensorBoard then hides every earlier event at a step >= S + 1 (its
documented purge), and the resumed run's points replace them. That holds only if TensorBoard reads
the resumed run's file after the earlier ones. It reads a run's files in name order, and a name is
`events.out.tfevents.SECONDS.HOST.PID.N` with N a per-process counter compared as text (`.10`
sorts before `.9`). So a new writer starts in a later second than every file already there
(`_after_existing`; at most a second's wait, only when one was started in this second; a file
dated ahead of this clock is named on stderr after `WAIT_SECONDS`, and the writer starts anyway).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

FLUSH_SECONDS = 10  # a watcher sees a run's points within this, besides the flush at each round or checkpoint
WAIT_SECONDS = 2.0  # for a later second than the newest event file: 1 s at most unless that file is dated ahead


class EventLog:
    """A run's TensorBoard writer. `resumed_at`: the step (or round) the run goes on after."""

    def __init__(self, log_dir: Path, resumed_at: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        _after_existing(Path(log_dir))
        self.writer = SummaryWriter(str(log_dir), purge_step=resumed_at + 1, flush_secs=FLUSH_SECONDS)

    def scalars(self, step: int, values: dict[str, Any], prefix: str = "", skip: tuple[str, ...] = ()) -> None:
        """Every finite number of `values` (nested dicts as `outer/inner`) at `step`."""
        for key, value in values.items():
            if key in skip:
                continue
            tag = f"{prefix}{key}"
            if isinstance(value, dict):
                self.scalars(step, value, f"{tag}/")
            elif isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                self.writer.add_scalar(tag, value, step)

    def image(self, tag: str, step: int, image: np.ndarray) -> None:
        """An (H, W, 3) uint8 RGB image (a render, a landscape)."""
        self.writer.add_image(tag, np.ascontiguousarray(image), step, dataformats="HWC")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _after_existing(log_dir: Path, wait: float = WAIT_SECONDS) -> None:
    """Return once the wall-clock second is later than that of every event file in `log_dir`, or
    after `wait` s, saying which file is dated ahead of this clock (copied from a machine whose
    clock was ahead, or this clock set back): waiting for it could take hours."""
    newest: tuple[int, str] | None = None
    for path in log_dir.glob("events.out.tfevents.*"):
        field = path.name.split(".")[3]
        if field.isdigit() and (newest is None or int(field) > newest[0]):
            newest = (int(field), path.name)
    deadline = time.monotonic() + wait
    while newest is not None and int(time.time()) <= newest[0]:
        if time.monotonic() >= deadline:
            print(
                f"events: {log_dir / newest[1]} is dated {newest[0] - int(time.time())} s ahead of this clock; "
                "TensorBoard may show the steps this run redoes beside the ones they replace "
                "(metrics.jsonl is not affected)",
                file=sys.stderr,
            )
            return
        time.sleep(0.05)


def read_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] as TensorBoard shows them (purged events left out), for tests and reports."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
