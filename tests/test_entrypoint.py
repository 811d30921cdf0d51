"""deploy/entrypoint.sh, run as the images run it (as root): the command runs as the unprivileged
user, with copies of the keys that user alone can read, while the originals stay unreadable to it."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

ENTRYPOINT = Path(__file__).resolve().parents[1] / "deploy" / "entrypoint.sh"
UID = 4242  # the images' user is 1000; any unprivileged uid does here
pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the entry point's work needs root, as in the images")


def run(tmp_path: Path, *command: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "FEDGRASP_KEYS_IN": str(tmp_path / "in"), "FEDGRASP_KEYS": str(tmp_path / "out")}
    env["FEDGRASP_UID"] = str(UID)
    return subprocess.run(["sh", str(ENTRYPOINT), *command], capture_output=True, text=True, env=env, timeout=30)


@pytest.fixture
def keys():
    # a folder the user can pass through (pytest's tmp_path is under root's 0700 folder)
    tmp_path = Path(tempfile.mkdtemp())
    tmp_path.chmod(0o755)
    (tmp_path / "in" / "sites").mkdir(parents=True)
    for name, text in (("server.key", "private"), ("sites/a.pub", "public")):
        (tmp_path / "in" / name).write_text(text)
        (tmp_path / "in" / name).chmod(0o600)  # as the host keeps them: their owner's alone
    yield tmp_path
    shutil.rmtree(tmp_path)


def test_the_command_runs_unprivileged_with_keys_only_it_can_read(keys):
    out = keys / "out"
    shown = run(keys, "sh", "-c", f'id -u; cat {out}/server.key; echo; stat -c "%a %u" {out}/server.key {out}/sites')
    assert shown.returncode == 0, shown.stderr
    uid, secret, mode_file, mode_dir = shown.stdout.splitlines()
    assert (uid, secret, mode_file, mode_dir) == (str(UID), "private", f"400 {UID}", f"500 {UID}")
    original = run(keys, "cat", str(keys / "in" / "server.key"))
    assert original.returncode != 0 and "Permission denied" in original.stderr  # the host's file stays its owner's
    assert "not a tmpfs" in shown.stderr  # this test's folder is on disk: the entry point says so
    written = run(keys, "sh", "-c", f"echo x > {out}/server.key")
    assert written.returncode != 0  # read-only to the user too


def test_without_root_the_command_runs_as_is(keys):
    done = subprocess.run(
        ["sh", str(ENTRYPOINT), "id", "-u"], capture_output=True, text=True, user=UID, timeout=30, cwd="/"
    )
    assert done.returncode == 0 and done.stdout.strip() == str(UID) and not (keys / "out").exists()
