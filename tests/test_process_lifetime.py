"""Killed however it is killed, `server` leaves no flower-superlink serving (issue 17, item 5)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.transport import spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")


def _superlinks(run_dir: Path) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(b"flower-superlink" in c for c in cmdline) and str(run_dir).encode() in b" ".join(cmdline):
            pids.append(int(proc.name))
    return pids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _server_with_its_superlink(tmp_path: Path) -> tuple[subprocess.Popen, int, Path]:
    run = tmp_path / "run"
    argv = [str(BIN / "server"), "--federation", str(REPO / "deploy/federations/pool-fed.toml"), "--run-dir", str(run)]
    server = subprocess.Popen(
        [*argv, "--port", str(spare_loopback_port())], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 120
    while not (links := _superlinks(run)) or not (run / "superlink.log").exists():
        assert server.poll() is None and time.monotonic() < deadline, "the server never started its SuperLink"
        time.sleep(0.2)
    time.sleep(1.0)  # past its start: the SuperLink is serving and waiting for sites
    return server, links[0], run


@pytest.mark.parametrize("sig, code", [(signal.SIGKILL, -signal.SIGKILL), (signal.SIGHUP, 129)])
def test_the_superlink_dies_with_its_server(tmp_path, sig, code):
    server, link, _ = _server_with_its_superlink(tmp_path)
    try:
        os.kill(server.pid, sig)
        assert server.wait(timeout=60) == code
        deadline = time.monotonic() + 30
        while _alive(link) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(link), f"flower-superlink {link} still runs after its server got signal {sig}"
    finally:
        server.kill()
        if _alive(link):
            os.kill(link, signal.SIGKILL)
