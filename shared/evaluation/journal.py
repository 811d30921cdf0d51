"""An evaluation's finished episodes on disk, so a killed evaluation resumes where it stopped.

A grasp evaluation at `small` runs for most of an hour; without this, a session that ends inside
it loses every episode played so far. `EpisodeJournal` is a JSON-lines file: a first line with the
evaluation's settings, then one line per finished episode (its per-object outcome record,
`shared.evaluation.outcomes.EpisodeOutcome`), each flushed and fsynced before the next episode starts. Opening a journal whose
settings differ starts it afresh (the old episodes belong to another evaluation); a torn last line
(a kill mid-write) is dropped. Episodes are deterministic given (scene, repeat): the planner of
repeat r is built from seed + r for each episode, so a resumed evaluation scores what an
uninterrupted one would (`tests/test_journal.py`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from shared.evaluation.outcomes import EpisodeOutcome, Key


class EpisodeJournal:
    """Outcomes of finished episodes of one evaluation, kept in `path` (created when missing)."""

    def __init__(self, path: Path, settings: dict[str, Any]) -> None:
        self.path = Path(path)
        self.settings = json.loads(json.dumps(settings))  # as it reads back
        self.stale = False  # the file held another evaluation's episodes (dropped)
        self.outcomes: dict[Key, EpisodeOutcome] = self._read()
        if not self.outcomes:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._write_lines([{"settings": self.settings}], "w")

    def __contains__(self, key: Key) -> bool:
        return key in self.outcomes

    def __len__(self) -> int:
        return len(self.outcomes)

    def add(self, outcome: EpisodeOutcome) -> None:
        self.outcomes[outcome.key] = outcome
        self._write_lines([outcome.to_record()], "a")

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)

    def _read(self) -> dict[Key, EpisodeOutcome]:
        """The episodes already in the file, when its settings are this evaluation's (else none)."""
        try:
            lines = self.path.read_text().splitlines()
        except (FileNotFoundError, UnicodeDecodeError):
            return {}
        records = []
        for line in lines:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a torn last line; anything after it is not trusted either
        if not records or records[0] != {"settings": self.settings}:
            self.stale = bool(records)
            return {}
        outcomes: dict[Key, EpisodeOutcome] = {}
        good = [records[0]]
        for r in records[1:]:
            try:
                outcome = EpisodeOutcome.from_record(r)
            except (KeyError, TypeError, ValueError, AttributeError):
                break
            outcomes[outcome.key] = outcome
            good.append(r)
        # rewrite what was understood, so a torn tail never sits between two good lines
        self._write_lines(good, "w")
        return outcomes

    def _write_lines(self, records: list[dict[str, Any]], mode: str) -> None:
        text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
        if mode == "w":
            tmp = self.path.with_name(self.path.name + ".tmp")
            with open(tmp, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            return
        with open(self.path, "a") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


class MemoryJournal:
    """An evaluation's finished episodes kept in memory only: what the worker processes sent, for an
    evaluation that keeps no journal on disk."""

    def __init__(self) -> None:
        self.outcomes: dict[Key, EpisodeOutcome] = {}

    def __contains__(self, key: Key) -> bool:
        return key in self.outcomes

    def __len__(self) -> int:
        return len(self.outcomes)

    def add(self, outcome: EpisodeOutcome) -> None:
        self.outcomes[outcome.key] = outcome
