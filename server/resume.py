"""Where `server --resume` continues a run killed at any moment.

A round's files are written in this order (server/round_log.py): its `metrics.jsonl` line, then its
checkpoint's tensors, then the sidecar, each atomically (a temporary `.NAME.XXXX.tmp`, synced, then
renamed). A kill can leave: temporary files; a round whose line is there but whose checkpoint is
not (or is torn, or holds non-finite weights, from a disk that lied or a bad round); a torn last
line. So a resume continues from the newest round whose sidecar and tensors load and are finite,
falling back round by round; removes the temporaries; and keeps exactly the metrics lines of the
rounds it keeps (a torn line and the lines of rounds to be rerun are dropped), rewriting the file
atomically. A run killed before its round-0 checkpoint starts again from round 0.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from shared.base.errors import UserError
from shared.base.files import atomic_write_text

log = logging.getLogger("fedgrasp.server")


@dataclass
class ResumePoint:
    round: int = 0  # the rounds done; the next one is round + 1
    checkpoint: Path | None = None  # its .safetensors (None: start from new weights)
    skipped: list[str] = field(default_factory=list)  # checkpoints passed over, with why
    removed: list[Path] = field(default_factory=list)  # stale temporary files
    dropped_lines: int = 0  # metrics lines dropped (torn, or of rounds to be rerun)


def checkpoint_problem(sidecar: Path) -> str | None:
    """Why the checkpoint of `sidecar` (round-NNNN.json) cannot be resumed from (None if it can)."""
    import torch

    from shared.engine.checkpoint import load_checkpoint

    try:
        tensors, meta = load_checkpoint(sidecar.with_suffix(".safetensors"))
        int(meta["round"])
    except UserError as e:
        return str(e)
    except (KeyError, TypeError, ValueError):
        return f"{sidecar} names no round"
    bad = next((k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()), None)
    return None if bad is None else f"{sidecar.with_suffix('.safetensors')}: {bad} is not finite"


def resume_point(run_dir: Path) -> ResumePoint:
    """Find where to go on, and tidy `run_dir` to match (temporaries removed, metrics trimmed)."""
    point = ResumePoint()
    for tmp in sorted(run_dir.rglob(".*.tmp")):
        if tmp.is_file():
            tmp.unlink()
            point.removed.append(tmp)
    for sidecar in sorted((run_dir / "rounds").glob("round-*.json"), reverse=True):
        problem = checkpoint_problem(sidecar)
        if problem is None:
            point.round = int(json.loads(sidecar.read_text())["round"])
            point.checkpoint = sidecar.with_suffix(".safetensors")
            break
        point.skipped.append(problem)
        log.warning("resume: passing over %s", problem)
    point.dropped_lines = trim_metrics(run_dir / "metrics.jsonl", point.round if point.checkpoint else -1)
    return point


def trim_metrics(path: Path, last_round: int) -> int:
    """Keep the lines of rounds 0..last_round that parse; the number of lines dropped."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text(errors="replace").splitlines():
        try:
            ok = int(json.loads(line)["round"]) <= last_round
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            ok = False
        if ok:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(ln + "\n" for ln in kept))
    return dropped
