"""Tests for scenarios.fetch.fetch_ycb against a local HTTP server (127.0.0.1 only)."""

from __future__ import annotations

import hashlib
import io
import os
import re
import socket
import tarfile
import threading
import time
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import SimpleNamespace

import pytest

from scenarios.fetch import DEFAULT_YCB_URL, FetchError, Limits, fetch_ycb

YCB_SRC = Path(__file__).resolve().parents[2] / "shared" / "assets" / "ycb"
SUBSET = ("YcbFoamBrick", "YcbHammer", "YcbStrawberry")
UPSTREAM_PREFIX = "pybullet-object-models-master/pybullet_object_models/ycb_objects"

pytestmark = pytest.mark.skipif(
    not all((YCB_SRC / n / "model.urdf").is_file() for n in SUBSET), reason=f"shared YCB assets not found at {YCB_SRC}"
)


# --------------------------------------------------------------------------- archives
def _tar_bytes(prefix: str = UPSTREAM_PREFIX, extra: list[tarfile.TarInfo] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name in SUBSET:
            tar.add(YCB_SRC / name, arcname=f"{prefix}/{name}")
        for info in extra or []:
            tar.addfile(info, io.BytesIO(b"x" * info.size) if info.isfile() else None)
    return buf.getvalue()


def _zip_bytes() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in SUBSET:
            for f in sorted((YCB_SRC / name).iterdir()):
                zf.write(f, f"ycb-main/models/{name}/{f.name}")
    return buf.getvalue()


@pytest.fixture(scope="module")
def tar_gz() -> bytes:
    return _tar_bytes()


# --------------------------------------------------------------------------- server
class _Handler(BaseHTTPRequestHandler):
    """Serves server.files; supports Range, a one-shot cut after K bytes, 404, ignoring Range, stalling."""

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        state = self.server.state  # type: ignore[attr-defined]
        rng = self.headers.get("Range")
        state.seen.append((self.path, rng))
        body = state.files.get(self.path)
        if body is None:
            self.send_error(404, "Not Found")
            return
        if state.stall:
            time.sleep(state.stall)
        start = 0
        if rng and not state.ignore_range:
            start = int(re.fullmatch(r"bytes=(\d+)-", rng)[1])
            if start >= len(body):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(body)}")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
        else:
            self.send_response(200)
        if not state.no_length:
            self.send_header("Content-Length", str(len(body) - start))
        self.end_headers()
        payload = body[start:]
        if state.cut_after is not None:
            payload, state.cut_after = payload[: state.cut_after], None
        self.wfile.write(payload)
        self.close_connection = True


@pytest.fixture
def server():
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    httpd.daemon_threads = True
    state = SimpleNamespace(files={}, seen=[], cut_after=None, ignore_range=False, stall=0.0, no_length=False)
    httpd.state = state
    state.url = lambda path: f"http://127.0.0.1:{httpd.server_address[1]}{path}"
    thread = threading.Thread(target=httpd.serve_forever, args=(0.02,), daemon=True)
    thread.start()
    yield state
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture
def out(tmp_path: Path) -> Path:
    d = tmp_path / "out"
    d.mkdir()
    return d


def _assert_same_tree(root: Path, names: tuple[str, ...] = SUBSET) -> None:
    assert sorted(p.name for p in root.iterdir()) == sorted(names)
    for name in names:
        src = sorted(p.name for p in (YCB_SRC / name).iterdir())
        assert sorted(p.name for p in (root / name).iterdir()) == src
        for f in src:
            assert (root / name / f).read_bytes() == (YCB_SRC / name / f).read_bytes(), f"{name}/{f}"


def _one_line(err: pytest.ExceptionInfo) -> str:
    msg = str(err.value)
    assert msg.strip() and "\n" not in msg
    return msg


# --------------------------------------------------------------------------- tests
def test_default_url_is_the_pinned_commits_tarball():
    commit = "57cc4007607f6bcbb0a5364ccab7636faf7a91e4"  # eleramp/pybullet-object-models, 2020-06-05
    assert f"https://github.com/eleramp/pybullet-object-models/archive/{commit}.tar.gz" == DEFAULT_YCB_URL


def test_fetch_upstream_layout_tar_gz(server, out, tar_gz):
    server.files["/master.tar.gz"] = tar_gz
    root = out / "ycb"
    installed = fetch_ycb(root, server.url("/master.tar.gz"), progress=False)
    assert installed.names == sorted(SUBSET)
    # the test copies lack their textures (and some visual meshes): installed, and reported
    assert installed.missing and all(f.split("/")[0] in SUBSET for f in installed.missing)
    assert "YcbFoamBrick/texture_map.png" in installed.missing
    _assert_same_tree(root)
    assert sorted(os.listdir(out)) == ["ycb"]  # no .part, no temp dirs left


def test_interrupted_download_resumes(server, out, tar_gz):
    server.files["/a.tgz"] = tar_gz
    cut = len(tar_gz) // 3
    server.cut_after = cut
    root = out / "ycb"
    with pytest.raises(FetchError) as err:
        fetch_ycb(root, server.url("/a.tgz"), progress=False)
    assert "incomplete" in _one_line(err) or "interrupted" in str(err.value)
    assert not root.exists()
    part = out / ".ycb.download.part"
    assert part.stat().st_size == cut

    assert fetch_ycb(root, server.url("/a.tgz"), progress=False).names == sorted(SUBSET)
    assert server.seen[-1] == ("/a.tgz", f"bytes={cut}-")
    _assert_same_tree(root)
    assert not part.exists()


def test_server_ignoring_range_restarts_from_scratch(server, out, tar_gz):
    server.files["/a.tgz"] = tar_gz
    server.ignore_range = True
    (out / ".ycb.download.part").write_bytes(b"stale bytes from another download")
    assert fetch_ycb(out / "ycb", server.url("/a.tgz"), progress=False).names == sorted(SUBSET)
    assert server.seen[-1][1] is not None  # a Range was asked for, answered with 200
    _assert_same_tree(out / "ycb")


def test_complete_part_from_earlier_run_is_used(server, out, tar_gz):
    server.files["/a.tgz"] = tar_gz
    (out / ".ycb.download.part").write_bytes(tar_gz)
    assert fetch_ycb(out / "ycb", server.url("/a.tgz"), progress=False).names == sorted(SUBSET)
    assert server.seen == [("/a.tgz", f"bytes={len(tar_gz)}-")]


def test_sha256_mismatch_and_match(server, out, tar_gz):
    server.files["/a.tgz"] = tar_gz
    root = out / "ycb"
    wrong = "0" * 64
    with pytest.raises(FetchError) as err:
        fetch_ycb(root, server.url("/a.tgz"), sha256=wrong, progress=False)
    actual = hashlib.sha256(tar_gz).hexdigest()
    msg = _one_line(err)
    assert wrong in msg and actual in msg
    assert os.listdir(out) == []  # root absent, no .part

    assert fetch_ycb(root, server.url("/a.tgz"), sha256=actual.upper(), progress=False).names == sorted(SUBSET)
    _assert_same_tree(root)


def test_http_404(server, out):
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/missing.tar.gz"), progress=False)
    assert "404" in _one_line(err)
    assert os.listdir(out) == []


def test_connection_refused(out):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", f"http://127.0.0.1:{port}/x.tar.gz", progress=False, timeout=5)
    assert "refused" in _one_line(err).lower()
    assert os.listdir(out) == []


def test_timeout(server, out, tar_gz):
    server.files["/slow.tgz"] = tar_gz
    server.stall = 1.0
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/slow.tgz"), progress=False, timeout=0.2)
    assert "timed out" in _one_line(err)
    assert not (out / "ycb").exists()


def test_corrupt_archive(server, out):
    server.files["/junk.tar.gz"] = os.urandom(50_000)
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/junk.tar.gz"), progress=False)
    _one_line(err)
    assert os.listdir(out) == []


def test_truncated_gzip_is_corrupt(server, out, tar_gz):
    server.files["/t.tar.gz"] = tar_gz[: len(tar_gz) // 2]  # complete download of a broken file
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/t.tar.gz"), progress=False)
    assert "corrupt" in _one_line(err)
    assert os.listdir(out) == []


def test_archive_without_objects(server, out):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("repo/README.md", "nothing here")
        zf.writestr("repo/NotYcb/model.urdf", "<robot/>")
    server.files["/empty.zip"] = buf.getvalue()
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/empty.zip"), progress=False)
    assert "Ycb" in _one_line(err)
    assert os.listdir(out) == []


def test_zip_archive_detected_by_content(server, out):
    server.files["/download?format=tar.gz"] = _zip_bytes()  # the URL's name lies
    root = out / "ycb"
    assert fetch_ycb(root, server.url("/download?format=tar.gz"), progress=False).names == sorted(SUBSET)
    _assert_same_tree(root)


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink", "hardlink"])
def test_unsafe_members_refused(server, out, kind):
    info = tarfile.TarInfo(
        {
            "dotdot": "../evil",
            "absolute": "/tmp/evil-fedgrasp",
            "symlink": f"{UPSTREAM_PREFIX}/YcbHammer/evil",
            "hardlink": f"{UPSTREAM_PREFIX}/YcbHammer/evil",
        }[kind]
    )
    if kind == "symlink":
        info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
    elif kind == "hardlink":
        info.type, info.linkname = tarfile.LNKTYPE, "/etc/passwd"
    else:
        info.size = 4
    server.files["/evil.tar.gz"] = _tar_bytes(extra=[info])
    with pytest.raises(FetchError) as err:
        fetch_ycb(out / "ycb", server.url("/evil.tar.gz"), progress=False)
    assert "refusing" in _one_line(err)
    assert os.listdir(out) == []
    assert not (out.parent / "evil").exists()


def test_existing_root_keeps_objects_unless_forced(server, out, tar_gz):
    server.files["/a.tgz"] = tar_gz
    root = out / "ycb"
    (root / "YcbHammer").mkdir(parents=True)
    (root / "YcbHammer" / "model.urdf").write_text("<robot name='mine'/>")
    (root / "YcbOther").mkdir()

    assert fetch_ycb(root, server.url("/a.tgz"), progress=False).names == ["YcbFoamBrick", "YcbStrawberry"]
    assert (root / "YcbHammer" / "model.urdf").read_text() == "<robot name='mine'/>"
    assert sorted(os.listdir(root)) == ["YcbFoamBrick", "YcbHammer", "YcbOther", "YcbStrawberry"]

    assert fetch_ycb(root, server.url("/a.tgz"), progress=False, force=True).names == sorted(SUBSET)
    (root / "YcbOther").rmdir()
    _assert_same_tree(root)
    assert sorted(os.listdir(out)) == ["ycb"]


def test_root_not_writable(server, out, tar_gz, monkeypatch):
    server.files["/a.tgz"] = tar_gz
    out.chmod(0o500)
    if os.geteuid() == 0:  # root may write anyway: let the permission check see what a user would
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == out else real_access(p, mode))
    try:
        with pytest.raises(FetchError) as err:
            fetch_ycb(out / "ycb", server.url("/a.tgz"), progress=False)
        assert "cannot write" in _one_line(err)
    finally:
        out.chmod(0o755)
    assert server.seen == []  # failed before downloading


@pytest.mark.parametrize("where", ["root", "parent"])
def test_root_path_blocked_by_a_file(server, out, tar_gz, where):
    server.files["/a.tgz"] = tar_gz
    (out / "ycb").write_text("not a folder")
    root = out / "ycb" if where == "root" else out / "ycb" / "objects"
    with pytest.raises(FetchError) as err:
        fetch_ycb(root, server.url("/a.tgz"), progress=False)
    assert "not a directory" in _one_line(err)
    assert os.listdir(out) == ["ycb"] and server.seen == []


def test_install_failure_leaves_root_untouched_and_keeps_download(server, out, tar_gz, monkeypatch):
    import scenarios.fetch as fetch

    server.files["/a.tgz"] = tar_gz
    root = out / "ycb"
    (root / "YcbHammer").mkdir(parents=True)
    real_replace = os.replace

    def deny_into_root(src, dst):
        if Path(dst).parent == root:
            raise PermissionError(13, "Permission denied", str(dst))
        real_replace(src, dst)

    monkeypatch.setattr(fetch.os, "replace", deny_into_root)
    with pytest.raises(FetchError) as err:
        fetch_ycb(root, server.url("/a.tgz"), progress=False)
    assert "Permission denied" in _one_line(err)
    assert os.listdir(root) == ["YcbHammer"]
    assert sorted(os.listdir(out)) == [".ycb.download.part", "ycb"]  # temp dir gone, download kept

    monkeypatch.setattr(fetch.os, "replace", real_replace)
    assert fetch_ycb(root, server.url("/a.tgz"), progress=False).names == ["YcbFoamBrick", "YcbStrawberry"]
    assert server.seen[-1] == ("/a.tgz", f"bytes={len(tar_gz)}-")  # nothing downloaded twice
    assert sorted(os.listdir(out)) == ["ycb"]


def test_fetch_ycb_command(server, out, tar_gz, capsys, monkeypatch):
    from scenarios.cli import main

    monkeypatch.delenv("FEDGRASP_OFFLINE")  # the tests' default; this server is on 127.0.0.1
    server.files["/a.tgz"] = tar_gz
    assert main(["fetch-ycb", "--root", str(out / "ycb"), "--url", server.url("/a.tgz")]) == 0
    assert sorted(p.name for p in (out / "ycb").iterdir()) == sorted(SUBSET)
    assert "3 objects installed, 3 present" in capsys.readouterr().err
    assert main(["fetch-ycb", "--root", str(out / "other"), "--url", server.url("/missing.tgz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("scenarios: error:") and not (out / "other").exists()


# --------------------------------------------------------------------------- limits (hostile archives)
@pytest.mark.parametrize(
    "limits, words",
    [
        (Limits(download_bytes=1000), "more than"),  # announced size over the cap
        (Limits(members=2), "more than 2 members"),
        (Limits(unpacked_bytes=10_000), "unpacks to more than 10000 bytes"),
    ],
)
def test_archives_beyond_the_limits_install_nothing(server, out, tar_gz, limits, words):
    server.files["/a.tgz"] = tar_gz
    with pytest.raises(FetchError, match=words):
        fetch_ycb(out / "ycb", server.url("/a.tgz"), progress=False, limits=limits)
    assert os.listdir(out) == []  # no object, no .part kept for a resume, no temp dirs


def test_unannounced_oversize_download_stops_at_the_limit(server, out, tar_gz, monkeypatch):
    """A server that sends no Content-Length: the download is cut at the cap, not at the end."""
    server.files["/a.tgz"] = tar_gz
    server.no_length = True
    with pytest.raises(FetchError, match="download passed 5000 bytes"):
        fetch_ycb(out / "ycb", server.url("/a.tgz"), progress=False, limits=Limits(download_bytes=5000))
    assert os.listdir(out) == []


def test_zip_bomb_is_refused_before_unpacking(server, out):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("YcbBomb/model.urdf", b"\0" * 5_000_000)  # 5 MB of zeros: a few kB compressed
    server.files["/b.zip"] = buf.getvalue()
    with pytest.raises(FetchError, match="unpacks to more than"):
        fetch_ycb(out / "ycb", server.url("/b.zip"), progress=False, limits=Limits(unpacked_bytes=1_000_000))
    assert os.listdir(out) == []
