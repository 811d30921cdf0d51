"""The YCB test objects as an upstream-style tarball, served over HTTP on 127.0.0.1 (never the internet)."""

from __future__ import annotations

import functools
import hashlib
import io
import tarfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

UPSTREAM_PREFIX = "pybullet-object-models-57cc4007607f6bcbb0a5364ccab7636faf7a91e4/pybullet_object_models/ycb_objects"


def ycb_tarball(src: Path, names: tuple[str, ...] | None = None, edit: dict[str, bytes] | None = None) -> bytes:
    """A tar.gz of the objects of src in the pinned repository's layout; `edit` replaces (or adds)
    files by "Object/file" name."""
    names = names or tuple(sorted(p.parent.name for p in src.glob("Ycb*/model.urdf")))
    edit = dict(edit or {})
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
        for name in names:
            files = {f"{name}/{f.name}": f.read_bytes() for f in sorted((src / name).iterdir())}
            files.update({k: v for k, v in edit.items() if k.startswith(f"{name}/")})
            for rel, data in files.items():
                info = tarfile.TarInfo(f"{UPSTREAM_PREFIX}/{rel}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@contextmanager
def serve(files: dict[str, bytes], folder: Path) -> Iterator[str]:
    """Serve files (name -> bytes) from folder on a free loopback port; yields the base URL."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
    httpd.daemon_threads = True
    thread = threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
