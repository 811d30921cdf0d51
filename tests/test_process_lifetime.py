"""Killed however it is killed, `server` leaves no flower-superlink and no nginx serving, and its
port free; SIGTERM (what `kill`, systemd and `docker stop` send) ends `server` and `client`
within 10 s at any stage, with nothing of Flower's left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from process_table import alive, descendants, port_free, servers_children

from shared.federation.transport import spare_loopback_port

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
    children = {**servers_children(run), **descendants(server.pid)}
    assert any(b"flower-superlink" in c for c in children.values()) and any(b"nginx" in c for c in children.values())
    assert any(b"shared.base.private_net" in c for c in children.values())  # the relay into the SuperLink's network
    return server, children, port


@pytest.mark.parametrize(
    "sig, code, within", [(signal.SIGKILL, -signal.SIGKILL, 60), (signal.SIGHUP, 129, 60), (signal.SIGTERM, 143, 10)]
)
@pytest.mark.slow
def test_hard_kill_leaves_no_superlink_or_proxy_serving(tmp_path, sig, code, within):
    server, children, port = _server_and_its_children(tmp_path)
    try:
        os.kill(server.pid, sig)
        if sig == signal.SIGTERM:
            time.sleep(0.3)
            os.kill(server.pid, sig)  # systemd and docker repeat it: the second must not cut the cleanup short
        assert server.wait(timeout=within) == code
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


def sigterm_ends_the_server(server: subprocess.Popen, run: Path, port: int, when: str) -> None:
    """SIGTERM ends `server` with 143 within 10 s, none of its processes left, its port free."""
    children = {**servers_children(run), **descendants(server.pid)}
    started = time.monotonic()
    os.kill(server.pid, signal.SIGTERM)
    assert server.wait(timeout=10) == 143 and time.monotonic() - started < 10
    time.sleep(0.5)
    left = {p: c.decode(errors="replace")[:80] for p, c in children.items() if alive(p)}
    assert not left, f"still running after SIGTERM {when}: {left}"
    assert port_free(port)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_mid_round_ends_a_site_and_then_the_server_within_10_s(tmp_path):
    from test_federation_e2e import start_clients, start_server, stop

    port = spare_loopback_port()
    server = start_server(tmp_path, port, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    clients = start_clients(tmp_path, port)
    try:
        deadline = time.monotonic() + 300
        # its round runs: Flower's ClientApp process (through the site's FAB guard, client/pinned_flower.py)
        while not any(
            b"flwr-clientapp" in c or b"client.pinned_flower" in c for c in descendants(clients[0].pid).values()
        ):
            assert time.monotonic() < deadline and server.poll() is None, "no site ever started a round"
            time.sleep(0.2)
        below = descendants(clients[0].pid)
        started = time.monotonic()
        os.kill(clients[0].pid, signal.SIGTERM)
        assert clients[0].wait(timeout=10) == 143 and time.monotonic() - started < 10
        time.sleep(0.5)
        assert not {p: c for p, c in below.items() if alive(p)}, "the site left processes running"
        run = tmp_path / "run"
        sigterm_ends_the_server(server, run, port, "mid-round")
    finally:
        stop([server, *clients])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_during_the_final_evaluation_ends_the_server_within_10_s(tmp_path):
    from test_federation_e2e import start_clients, stop

    views = tmp_path / "held-out.mcap"  # enough held-out views that the evaluation lasts seconds
    rendered = subprocess.run(
        [str(BIN / "scenarios"), "render", "--scenario", "prism-simple", "--scenes", "3", "--test-views"]
        + ["--no-demos", "--out", str(views)],
        capture_output=True,
        text=True,
    )
    assert rendered.returncode == 0, rendered.stderr
    fed = tmp_path / "one.toml"
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 2\nmin_clients = 2\nround_timeout = 600\neval_every = 1\n')
    port, run = spare_loopback_port(), tmp_path / "run"
    argv = [str(BIN / "server"), "--federation", str(fed), "--run-dir", str(run), "--port", str(port)]
    server = subprocess.Popen([*argv, "--eval-data", str(views)], stdout=subprocess.PIPE, text=True)
    clients = start_clients(tmp_path, port)
    try:
        assert server.stdout is not None
        last_round = False
        for line in server.stdout:  # Flower's log, relayed: the last round's replies are in, its evaluation begun
            last_round = last_round or "[ROUND 1/1]" in line
            if last_round and "Global evaluation" in line:
                break
        else:
            raise AssertionError(f"the server ended ({server.wait()}) before its final evaluation")
        sigterm_ends_the_server(server, run, port, "in the final evaluation")
        rounds = [json.loads(line)["round"] for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert rounds == [0], "the evaluation had ended before the signal: this test did not test it"
    finally:
        stop([server, *clients])
