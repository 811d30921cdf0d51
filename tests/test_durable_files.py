"""Atomic writes are durable too: the file and its folder are synced."""

from __future__ import annotations

import os

import numpy as np

from shared.base import files


def test_atomic_writes_sync_the_file_then_the_folder(tmp_path, monkeypatch):
    synced: list[str] = []
    real = os.fsync

    def recording(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(files.os, "fsync", recording)
    files.atomic_write_text(tmp_path / "a.json", "{}")
    assert len(synced) == 2 and synced[0].endswith(".tmp") and synced[1] == str(tmp_path)
    assert (tmp_path / "a.json").read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]

    synced.clear()
    with files.atomic_path(tmp_path / "b.npy") as tmp, open(tmp, "wb") as f:  # a writer that never syncs
        np.save(f, np.arange(3))
    assert len(synced) == 2 and synced[1] == str(tmp_path)
