"""Killed however it is killed, `server` leaves no flower-superlink and no nginx serving, and its
port free (issue 17, item 5)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from process_table import alive, port_free, servers_children

from shared.transport import spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")


def _server_and_its_children(tmp_path: Path) -> tuple[subprocess.Popen, dict[int, bytes], int]:
    run = tmp_path / "run"
    port = spare_loopback_port()
    argv = [str(BIN / "server"), "--federation", str(REPO / "deploy/federations/pool-fed.toml"), "--run-dir", str(run)]
    server = subprocess.Popen([*argv, "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (run / "proxy" / "nginx.pid").exists() or not (run / "flwr-app").exists():
        assert server.poll() is None and time.monotonic() < deadline, "the server never opened its port"
        time.sleep(0.2)
    time.sleep(1.0)  # past its start: the SuperLink is serving, the run submitted, waiting for sites
    children = servers_children(run)
    assert any(b"flower-superlink" in c for c in children.values()) and any(b"nginx" in c for c in children.values())
    return server, children, port


@pytest.mark.parametrize("sig, code", [(signal.SIGKILL, -signal.SIGKILL), (signal.SIGHUP, 129)])
def test_hard_kill_leaves_no_superlink_or_proxy_serving(tmp_path, sig, code):
    server, children, port = _server_and_its_children(tmp_path)
    try:
        os.kill(server.pid, sig)
        assert server.wait(timeout=60) == code
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = {pid: cmd.decode(errors="replace")[:80] for pid, cmd in children.items() if alive(pid)}
        assert not left, f"still running after the server got signal {sig}: {left}"
        assert port_free(port), f"port {port} still taken"
    finally:
        server.kill()
        for pid in children:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
