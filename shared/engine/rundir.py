"""What every training run directory holds (backbone and grasp runs alike): the resolved
`config.json`, `checkpoints/step-NNNNNNN.*` and `metrics.jsonl`; the loop that fills them is
`shared.engine.training`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes, atomic_write_json


def start_or_resume(
    run_dir: Path,
    resume: bool,
    fresh: dict[str, Any],
    must_match: tuple[str, ...],
    what: str,
    given: dict[str, tuple[str, Any]] | None = None,
) -> dict[str, Any]:
    """The run's config: on resume the stored one (its `must_match` entries must equal `fresh`'s;
    `what` names them for the user), otherwise `fresh`, written to a new run directory. `given`:
    config key -> (the option, the value the user gave, None when not given); a resumed run keeps
    its own values (its schedule and draws depend on them), so a given value that differs is refused
    in one line naming the option, never silently replaced by the stored one."""
    path = run_dir / "config.json"
    if resume:
        if not path.is_file():
            raise UserError(f"--resume: {run_dir} holds no run (no config.json)")
        config = json.loads(path.read_text())
        if any(config.get(k) != fresh[k] for k in must_match):
            raise UserError(f"--resume: {what} differ from the run in {run_dir}")
        for key, (option, value) in (given or {}).items():
            if value is not None and config.get(key) != value:
                raise UserError(
                    f"--resume: {option} {value} differs from the run's {config.get(key)} in {run_dir}; a run keeps "
                    f"the {option} it started with (its schedule and draws depend on it): leave {option} out to "
                    "resume it, or start a new --run-dir"
                )
        return config
    if path.exists():
        raise UserError(f"{run_dir} already holds a run; pass --resume to continue it or choose a new --run-dir")
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, fresh)
    return fresh


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint whose sidecar exists (the sidecar is written last)."""
    sidecars = sorted((run_dir / "checkpoints").glob("step-*[0-9].json"))
    return sidecars[-1].with_suffix(".safetensors") if sidecars else None


def truncate_metrics(path: Path, step: int) -> None:
    """Drop the metrics lines after `step` (they belong to steps a resume repeats)."""
    if path.exists():
        keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
        atomic_write_bytes(path, ("\n".join(keep) + "\n").encode() if keep else b"")
