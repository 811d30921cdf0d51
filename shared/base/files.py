"""Writing files so that nobody ever sees half of one: every file fedgrasp writes goes through here.

The content goes to a temporary name in the destination's folder (`.NAME.XXXX.tmp`), is synced,
and is renamed over the destination in one step, and the folder is synced so that the rename
survives a crash; on any failure the temporary file is removed and the destination is left as it
was.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from shared.base.errors import UserError


def read_user_file(path: Path, what: str) -> str:
    """The text of a file the user named (`what` says what it is); a missing or unreadable one is
    a one-line `UserError`."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{what} not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read {what} {path}: {e}".splitlines()[0]) from None


def temporary_name(path: Path) -> Path:
    """A fresh, empty temporary file beside `path` (its folder is created if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


@contextlib.contextmanager
def atomic_path(path: Path, mode: int | None = None) -> Iterator[Path]:
    """Yield a temporary path for a writer that wants a file name (safetensors, matplotlib);
    when the block ends without error it becomes `path` (with permissions `mode` if given)."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        if mode is not None:
            os.chmod(tmp, mode)
        _fsync_file(tmp)  # the writer may not have synced (safetensors, matplotlib do not)
        os.replace(tmp, path)
        fsync_folder(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(folder: Path) -> None:
    """Make a rename in `folder` durable (a crash right after it cannot bring back the old name)."""
    with contextlib.suppress(OSError):  # some file systems cannot open or sync a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: Path, data: bytes, mode: int | None = None) -> None:
    with atomic_path(Path(path), mode) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_text(path: Path, text: str, mode: int | None = None) -> None:
    atomic_write_bytes(path, text.encode(), mode)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def open_atomically(path: Path) -> tuple[IO[bytes], Path]:
    """A binary file open for streaming under a temporary name beside `path`; end it with
    `close_atomically` (for writers such as MCAP's that keep the file open while they work)."""
    tmp = temporary_name(Path(path))
    return open(tmp, "wb"), tmp


def close_atomically(file: IO[bytes] | None, tmp: Path | None, path: Path, finish: Callable[[], None] | None) -> None:
    """End a file opened by `open_atomically`: with `finish` (which completes its content), sync
    it and rename it to `path`; without (or if anything fails), remove it."""
    try:
        if finish is not None and file is not None and tmp is not None:
            finish()
            file.flush()
            os.fsync(file.fileno())
            file.close()
            os.replace(tmp, path)
            fsync_folder(Path(path).parent)
    finally:
        if file is not None and not file.closed:
            file.close()
        if tmp is not None and tmp.exists():
            tmp.unlink()
