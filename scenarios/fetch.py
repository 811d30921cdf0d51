"""Download and install the YCB object set for PyBullet.

``fetch_ycb(root)`` downloads an archive (by default the tarball of eleramp/pybullet-object-models
at the commit `scenarios/ycb-manifest.json` pins; `$FEDGRASP_YCB_URL` and `$FEDGRASP_YCB_SHA256`
override the source and the archive's checksum), checks every unpacked file against the manifest
(`scenarios.manifest`), and installs every ``Ycb*`` folder that holds a ``model.urdf`` as
``root/<name>/``. Downloads go to a hidden ``.part`` file
beside ``root`` and resume with an HTTP Range request; unpacking happens in a
temporary directory beside ``root`` and objects are moved into place by rename, so
``root`` never holds a half-extracted object. User and network problems raise
:class:`FetchError` with a one-line message.
"""

from __future__ import annotations

import gzip
import hashlib
import http.client
import os
import re
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from tqdm import tqdm

from scenarios.manifest import Manifest, ManifestError, load_manifest, verify_objects

PINNED = load_manifest()
DEFAULT_YCB_URL = PINNED.archive_url
URL_ENV, SHA256_ENV = "FEDGRASP_YCB_URL", "FEDGRASP_YCB_SHA256"
_CHUNK = 1 << 16


def ycb_source(url: str | None = None, sha256: str | None = None) -> tuple[str, str | None]:
    """(archive URL, its expected SHA-256 or None): the arguments, else the environment, else the pin."""
    url = url or os.environ.get(URL_ENV) or DEFAULT_YCB_URL
    return url, sha256 or os.environ.get(SHA256_ENV) or None


@dataclass(frozen=True)
class Limits:
    """What a download may be: the pinned archive is 34 MB in 212 files; a mirror or an attacker's
    archive beyond these is refused before it fills the disk (a gzip or zip bomb included)."""

    download_bytes: int = 1 << 30
    members: int = 10_000
    unpacked_bytes: int = 2 << 30


@dataclass(frozen=True)
class Installed:
    names: list[str]  # objects placed in root by this call
    missing: list[str]  # files the manifest lists that the archive lacked (of those objects)


class FetchError(Exception):
    """A download or install problem, with a one-line user-facing message."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class _ArchiveError(FetchError):
    """The downloaded file itself is unusable (so it is not worth resuming)."""


def fetch_ycb(
    root: Path,
    url: str = DEFAULT_YCB_URL,
    *,
    sha256: str | None = None,
    progress: bool | None = None,
    timeout: float = 60.0,
    force: bool = False,
    manifest: Manifest | None = PINNED,
    limits: Limits = Limits(),
) -> Installed:
    """Download url, verify, install the Ycb* object folders under root (sorted names in the result).

    Object folders already in root are kept (and left out of the result) unless force=True. Every
    unpacked file must be the manifest's (manifest=None skips that check: a set of one's own).
    """
    root = Path(root).expanduser().resolve()
    _check_writable(root)
    part = root.parent / f".{root.name}.download.part"
    try:
        _download(url, part, timeout=timeout, progress=progress, limit=limits.download_bytes)
        if sha256:
            _verify_sha256(part, sha256)
        installed = _unpack_and_install(part, root, force=force, manifest=manifest, limits=limits)
    except _ArchiveError:
        part.unlink(missing_ok=True)
        raise
    part.unlink(missing_ok=True)
    return installed


def _check_writable(root: Path) -> None:
    """Fail before downloading when root (or the folder it will be created in) is unusable."""
    existing = next(p for p in (root, *root.parents) if p.exists())
    if not existing.is_dir():
        raise FetchError(f"{existing} exists and is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise FetchError(f"cannot write to {existing}: permission denied")


def _download(url: str, part: Path, *, timeout: float, progress: bool | None, limit: int) -> None:
    """Fetch url into part, resuming a previous partial download when the server allows it."""
    offset = part.stat().st_size if part.is_file() else 0
    headers = {"User-Agent": "fedgrasp-fetch", **({"Range": f"bytes={offset}-"} if offset else {})}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout) as response:
            offset, expected = _resume_point(response, offset, part)
            if expected is not None and expected > limit:
                raise _ArchiveError(f"{url} is {expected} bytes, more than the {limit} a YCB archive may be")
            _stream(response, part, offset, expected, progress, limit)
    except urllib.error.HTTPError as e:
        e.close()  # release the error response's socket
        if e.code == 416 and offset:  # nothing left to send: the .part may already be complete
            if _content_range_total(e.headers.get("Content-Range")) == offset:
                return
            part.unlink(missing_ok=True)
            return _download(url, part, timeout=timeout, progress=progress, limit=limit)
        raise FetchError(f"download failed: HTTP {e.code} {e.reason} for {url}") from None
    except urllib.error.URLError as e:
        if isinstance(e.reason, TimeoutError):
            raise FetchError(f"timed out after {timeout:g}s waiting for {url}") from None
        raise FetchError(f"cannot reach {url}: {e.reason}") from None
    except TimeoutError:
        raise FetchError(f"timed out after {timeout:g}s downloading {url}; run again to resume") from None
    except (OSError, http.client.HTTPException) as e:
        raise FetchError(f"download of {url} interrupted: {e}; run again to resume") from None
    except ValueError as e:
        raise FetchError(f"invalid URL {url!r}: {e}") from None
    size = part.stat().st_size
    if expected is not None and size != expected:
        raise FetchError(f"download of {url} incomplete: got {size} of {expected} bytes; run again to resume")


def _resume_point(response: http.client.HTTPResponse, offset: int, part: Path) -> tuple[int, int | None]:
    """Return (bytes already on disk to keep, expected final size or None)."""
    length = response.headers.get("Content-Length", "")
    size = int(length) if length.isdigit() else None
    if response.status != 206:
        return 0, size
    content_range = response.headers.get("Content-Range", "")
    match = re.match(r"bytes (\d+)-", content_range)
    if not match or int(match[1]) != offset:
        part.unlink(missing_ok=True)
        raise FetchError(f"server resumed at the wrong offset (asked for byte {offset}); run again")
    total = _content_range_total(content_range)
    return offset, total if total is not None else (None if size is None else offset + size)


def _content_range_total(header: str | None) -> int | None:
    match = re.search(r"/(\d+)\s*$", header or "")
    return int(match[1]) if match else None


def _stream(
    response: http.client.HTTPResponse,
    part: Path,
    offset: int,
    expected: int | None,
    progress: bool | None,
    limit: int,
) -> None:
    part.parent.mkdir(parents=True, exist_ok=True)
    disable = None if progress is None else not progress
    with (
        open(part, "ab" if offset else "wb") as out,
        tqdm(
            total=expected,
            initial=offset,
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            desc=part.name.removeprefix(".").removesuffix(".download.part"),
            disable=disable,
        ) as bar,
    ):
        size = offset
        while chunk := response.read(_CHUNK):
            size += len(chunk)
            if size > limit:  # a server that sends more than it announced, or announced nothing
                raise _ArchiveError(f"download passed {limit} bytes, more than a YCB archive may be")
            out.write(chunk)
            bar.update(len(chunk))


def _verify_sha256(path: Path, expected: str) -> None:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    expected, actual = expected.strip().lower(), digest.hexdigest()
    if actual != expected:
        raise _ArchiveError(f"checksum mismatch: expected sha256 {expected}, got {actual}")


def _unpack_and_install(
    archive: Path, root: Path, *, force: bool, manifest: Manifest | None, limits: Limits
) -> Installed:
    work: Path | None = None
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".tmp", dir=root.parent))
        unpacked = work / "unpacked"
        unpacked.mkdir()
        _extract(archive, unpacked, limits)
        objects = _find_objects(unpacked)
        try:
            missing = verify_objects(objects, manifest) if manifest is not None else []
        except ManifestError as e:
            raise _ArchiveError(str(e)) from None
        names = _install(objects, work, root, force=force)
        return Installed(names, [f for f in missing if f.split("/")[0] in names])
    except OSError as e:
        raise FetchError(f"cannot install into {root}: {e.strerror or e}") from None
    finally:
        if work is not None:
            _rmtree(work)


def _extract(archive: Path, dest: Path, limits: Limits) -> None:
    """Unpack a tar (any compression) or zip archive after checking every member is safe and the
    whole within `limits` (counted from the headers, before anything is written)."""
    try:
        if tarfile.is_tarfile(archive):
            with tarfile.open(archive) as tar:
                members = _tar_members(tar, limits)
                # filter="data" exists from Python 3.11.4; members were checked anyway
                extra: dict[str, Any] = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
                tar.extractall(dest, members, **extra)
        elif zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                infos = zf.infolist()
                _within(limits, len(infos), sum(i.file_size for i in infos))
                for info in infos:
                    _check_name(info.filename)
                    if (info.external_attr >> 16) & 0o170000 not in (0, 0o100000, 0o040000):
                        raise _ArchiveError(f"refusing link or special file in archive: {info.filename!r}")
                zf.extractall(dest)  # zipfile stops each member at its declared size (and checks its CRC)
        else:
            raise _ArchiveError(f"{archive.name} is not a tar or zip archive (corrupt download?)")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, zlib.error, gzip.BadGzipFile) as e:
        raise _ArchiveError(f"corrupt archive {archive.name}: {e}") from None
    for folder, _, files in os.walk(dest):  # owner-writable, so replace/cleanup always work
        os.chmod(folder, 0o755)
        for name in files:
            os.chmod(os.path.join(folder, name), 0o644)


def _tar_members(tar: tarfile.TarFile, limits: Limits) -> list[tarfile.TarInfo]:
    """The members, read one header at a time so that a bomb stops at the limit, not at its end."""
    members: list[tarfile.TarInfo] = []
    total = 0
    while (member := tar.next()) is not None:
        members.append(member)
        total += member.size
        _within(limits, len(members), total)
        _check_name(member.name)
        if not (member.isfile() or member.isdir()):
            raise _ArchiveError(f"refusing link or special file in archive: {member.name!r}")
    return members


def _within(limits: Limits, members: int, unpacked: int) -> None:
    if members > limits.members:
        raise _ArchiveError(f"archive has more than {limits.members} members: not a YCB object set")
    if unpacked > limits.unpacked_bytes:
        raise _ArchiveError(f"archive unpacks to more than {limits.unpacked_bytes} bytes: not a YCB object set")


def _check_name(name: str) -> None:
    path = PurePosixPath(name.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts or (path.parts and ":" in path.parts[0]):
        raise _ArchiveError(f"refusing unsafe path in archive: {name!r}")


def _find_objects(tree: Path) -> dict[str, Path]:
    objects: dict[str, Path] = {}
    for urdf in sorted(tree.rglob("model.urdf")):
        if urdf.parent.name.startswith("Ycb") and urdf.is_file():
            objects.setdefault(urdf.parent.name, urdf.parent)
    if not objects:
        raise _ArchiveError("archive holds no Ycb* object folders with a model.urdf")
    return objects


def _install(objects: dict[str, Path], work: Path, root: Path, *, force: bool) -> list[str]:
    """Move object folders into root by rename; returns the names placed there."""
    if not root.exists():
        staged = work / "objects"
        staged.mkdir()
        for name, src in objects.items():
            os.replace(src, staged / name)
        os.replace(staged, root)
        return sorted(objects)
    trash = work / "replaced"
    trash.mkdir()
    installed = []
    for name, src in sorted(objects.items()):
        target = root / name
        if os.path.lexists(target):
            if not force:
                continue
            os.replace(target, trash / name)
        try:
            os.replace(src, target)
        except OSError:
            if os.path.lexists(trash / name):
                os.replace(trash / name, target)
            raise
        installed.append(name)
    return installed


def _rmtree(path: Path) -> None:
    for folder, _, _ in os.walk(path):
        os.chmod(folder, 0o755)
    shutil.rmtree(path, ignore_errors=True)
