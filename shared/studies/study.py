"""A study: named stages in one run directory, each resumable, with their wall times.

A stage's result file is written last (atomically), and a stage whose result exists is skipped
on `--resume`. A failing stage names itself and leaves the results of the earlier ones in place.
The comparison (shared.compare.pipeline) is one; every thesis experiment is written the same way.

Wall times (`timings.json`) count every segment of a stage: while a stage runs, its seconds so
far are written every `HEARTBEAT_S` to `timings-running.json` (and when it fails), so a stage
killed and resumed adds what it had done (to within one heartbeat) to its resumed segment.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from shared.base.errors import UserError
from shared.base.files import atomic_write_json

log = logging.getLogger(__name__)
HEARTBEAT_S = 10.0  # how often a running stage's seconds so far are saved
RUNNING = "timings-running.json"  # seconds of stages begun and not finished (earlier segments)
COMMITS = "commits.json"  # the code's commit at each stage's start (every segment) and end
CODE = ("shared", "server", "client", "scenarios", "deploy", "pyproject.toml")  # what a stage's results depend on


def code_commit() -> str:
    """The commit of the code this process runs (`+changes` when its code differs from that commit;
    `unknown` outside a git checkout)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--", *CODE], capture_output=True, text=True
        )
    except OSError:
        return "unknown"
    if head.returncode != 0:
        return "unknown"
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def open_study(run_dir: Path, marker_name: str, settings: dict[str, Any], resume: bool) -> None:
    """Claim `run_dir` for a study with `settings` (kept in `marker_name`); a resume must match them."""
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise UserError(f"{run_dir} already holds a study; pass --resume to continue it or choose a new --run-dir")
    marker = run_dir / marker_name
    if marker.exists():
        stored = json.loads(marker.read_text())
        changed = [k for k, v in settings.items() if stored.get(k) != v]
        if changed:
            raise UserError(f"--resume: {run_dir} was run with another {', '.join(changed)}")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(marker, settings)


@dataclass
class Study:
    label: ClassVar[str] = "study"  # how its progress lines start
    run_dir: Path
    timings: dict[str, float] = field(default_factory=dict)

    def path(self, *parts: str) -> Path:
        return self.run_dir.joinpath(*parts)

    def stage(self, name: str, result: Path, fn: Callable[[], Any]) -> Any:
        """Run `fn` unless `result` exists; failures name the stage."""
        if result.exists():
            log.info("stage %s: done before (%s)", name, result)
            return json.loads(result.read_text()) if result.suffix == ".json" else result
        print(f"{self.label}: stage {name} ...", flush=True)
        self._record_commit(name, "started")
        with _StageClock(self.path(RUNNING), name) as clock:
            try:
                out = fn()
            except UserError as e:
                raise UserError(f"stage {name} failed: {e}") from None
            except Exception as e:  # a bug or a crash inside a stage: say which stage, keep earlier results
                raise UserError(
                    f"stage {name} failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                ) from e
            self.timings[name] = round(clock.finish(), 1)
        self._record_commit(name, "finished")
        timings_path = self.path("timings.json")
        saved = json.loads(timings_path.read_text()) if timings_path.exists() else {}
        atomic_write_json(timings_path, {**saved, **self.timings})
        return out

    def _record_commit(self, name: str, when: str) -> None:
        """The code's commit when a stage started (each segment of it) and when it finished, in
        commits.json: a run resumed at a later commit shows which stages ran at which."""
        path = self.path(COMMITS)
        commits = json.loads(path.read_text()) if path.exists() else {}
        entry = commits.setdefault(name, {})
        if when == "started":
            entry.setdefault("started", []).append(code_commit())
        else:
            entry["finished"] = code_commit()
        atomic_write_json(path, commits)


class _StageClock:
    """One stage's wall seconds over all its segments: the earlier ones from `path`; this one's
    saved there every HEARTBEAT_S by a daemon thread, and on leaving: removed if `finish` was
    called, else kept for the next segment. Only the thread writes until it has been joined."""

    def __init__(self, path: Path, name: str) -> None:
        self.path, self.name = path, name
        self.earlier = float(_read(path).get(name, 0.0))
        self.start = time.perf_counter()
        self.finished = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, name=f"clock {name}", daemon=True)

    def seconds(self) -> float:
        return self.earlier + time.perf_counter() - self.start

    def _save(self, value: float | None) -> None:
        running = _read(self.path)
        if value is None:
            running.pop(self.name, None)
        else:
            running[self.name] = round(value, 1)
        atomic_write_json(self.path, running)

    def _beat(self) -> None:
        while not self.stop.wait(HEARTBEAT_S):
            self._save(self.seconds())

    def finish(self) -> float:
        """This stage is done: its total seconds (no longer kept as running once the block ends)."""
        self.finished = True
        return self.seconds()

    def __enter__(self) -> _StageClock:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self._save(None if self.finished else self.seconds())


def _read(path: Path) -> dict[str, float]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # none yet, or unreadable: start counting from zero
        return {}
