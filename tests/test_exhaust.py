"""Nobody without a key can exhaust the server through the sites' port: nginx's limits, measured on
127.0.0.1 against an upstream that counts what reaches it (server/proxy.py's limits and reasons)."""

from __future__ import annotations

import contextlib
import http.server
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from test_control_api import nginx_or_skip

from server.proxy import CHUNK, HEADER_TIMEOUT_S, PER_ADDRESS, PUSH_OBJECT, SIGNED, fleet_routes, post, start_proxy
from shared.base.processes import stop_group
from shared.federation.transport import spare_loopback_port


class Counting(http.server.BaseHTTPRequestHandler):
    """An upstream that answers every POST with 200 and counts the bodies it read."""

    seen: list[int] = []

    def do_POST(self):  # noqa: N802 (http.server's name)
        length = int(self.headers.get("Content-Length", 0))
        self.rfile.read(length)
        Counting.seen.append(length)
        self.send_response(200)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args):
        """Quiet: the test reads its own counts, not http.server's log."""


@pytest.fixture
def proxy_to_counter(tmp_path):
    nginx_or_skip()
    Counting.seen = []
    upstream = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Counting)
    threading.Thread(target=upstream.serve_forever, daemon=True).start()
    port = spare_loopback_port()
    proxy = start_proxy(tmp_path, "127.0.0.1", port, upstream.server_address[1], None)
    try:
        yield port, proxy
    finally:
        stop_group(proxy)
        upstream.shutdown()


def test_exhaust_an_oversized_body_gets_413_and_never_reaches_the_superlink(proxy_to_counter):
    port, _ = proxy_to_counter
    push = next(r for r in fleet_routes() if r.endswith("/" + PUSH_OBJECT))
    signed = dict.fromkeys(SIGNED, "0")
    assert post(f"http://127.0.0.1:{port}{push}", None, b"x" * CHUNK, headers=signed)[0] == 200  # a real push-object
    assert Counting.seen == [CHUNK]
    assert post(f"http://127.0.0.1:{port}{push}", None, b"x" * (3 * CHUNK), headers=signed)[0] == 413
    other = f"http://127.0.0.1:{port}{fleet_routes()[0]}"  # every other route's requests are small
    assert post(other, None, b"x" * 1000, headers=signed)[0] == 200
    assert post(other, None, b"x" * (2**20), headers=signed)[0] == 413
    assert Counting.seen == [CHUNK, 1000]  # refused by nginx, the upstream read nothing of them


def still_open(s: socket.socket) -> bool:
    """Whether the server has neither closed nor reset this connection (nothing arrives on it)."""
    try:
        return s.recv(1, socket.MSG_DONTWAIT | socket.MSG_PEEK) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False


def slow_connections(port: int, count: int, source: str, whole_headers: bool) -> list[socket.socket]:
    """`count` connections from `source` that send part of a request and then nothing: half its
    headers, or its headers and 10 of its 100 body bytes."""
    head = b"POST " + fleet_routes()[0].encode() + b" HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n"
    out = []
    for _ in range(count):
        s = socket.socket()
        s.bind((source, 0))
        try:
            s.connect(("127.0.0.1", port))
            s.sendall(head + (b"\r\n" + b"z" * 10 if whole_headers else b""))
        except OSError:  # refused or reset: a limit at work
            s.close()
            continue
        out.append(s)
    return out


@pytest.mark.slow
def test_exhaust_600_slow_connections_from_one_address_leave_another_served(proxy_to_counter, tmp_path):
    """300 connections that never finish their headers and 300 that never finish their bodies, all from
    127.0.0.2: the door admits PER_ADDRESS of them (held until nginx's header or body timeout) and
    drops the rest as they come."""
    port, _ = proxy_to_counter
    url = f"http://127.0.0.1:{port}{fleet_routes()[0]}"
    signed = dict.fromkeys(SIGNED, "0")
    held = slow_connections(port, 300, "127.0.0.2", False) + slow_connections(port, 300, "127.0.0.2", True)
    try:
        time.sleep(1.0)
        assert sum(still_open(s) for s in held) <= PER_ADDRESS
        started = time.monotonic()
        assert post(url, None, b"y" * 1000, headers=signed)[0] == 200  # a site on another address: served at once
        assert time.monotonic() - started < 2 and Counting.seen == [1000]  # no slow body reached the upstream
        cut = held[0]
        cut.settimeout(HEADER_TIMEOUT_S + 5)
        assert cut.recv(64) == b""  # closed by nginx once its headers were overdue
    finally:
        for s in held:
            s.close()


def vm_hwm_kib(pid: int) -> int:
    """Peak resident memory of a process (Linux /proc: VmHWM)."""
    from pathlib import Path

    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return 0


def one_site_server(tmp_path: Path) -> tuple[subprocess.Popen, int, Path]:
    """`server` for a 1-site, 1-round tiny federation on a spare loopback port: (process, port, run dir)."""
    from test_federation_e2e import BIN

    tmp_path.mkdir(parents=True, exist_ok=True)
    fed = tmp_path / "one.toml"
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 1\nmin_clients = 1\nround_timeout = 600\neval_every = 0\n')
    port, run = spare_loopback_port(), tmp_path / "run"
    server = subprocess.Popen(
        [str(BIN / "server"), "--federation", str(fed), "--run-dir", str(run), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return server, port, run


def one_site_round(tmp_path, load: int) -> tuple[float, int]:
    """A real 1-site, 1-round tiny federation with `load` slow connections from 127.0.0.2 held open on
    the server's port while it runs: (the round's seconds from the server's log, the SuperLink's peak KiB)."""
    import json

    from process_table import servers_children
    from test_federation_e2e import start_clients, stop

    server, port, run = one_site_server(tmp_path)
    held: list[socket.socket] = []
    clients = []
    try:
        deadline = time.monotonic() + 120
        while not (run / "proxy" / "nginx.pid").exists():
            assert server.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(1.0)
        half = load // 2
        held = slow_connections(port, half, "127.0.0.2", False) + slow_connections(port, load - half, "127.0.0.2", True)
        link = next(p for p, c in servers_children(run).items() if b"flower-superlink" in c)
        clients = start_clients(tmp_path, port, n=1)
        peak, deadline = 0, time.monotonic() + 600
        while server.poll() is None:  # the SuperLink's peak, sampled while the round runs
            assert time.monotonic() < deadline, "the round did not finish"
            with contextlib.suppress(OSError):
                peak = max(peak, vm_hwm_kib(link))
            time.sleep(0.5)
        assert server.returncode == 0
    finally:
        for s in held:
            s.close()
        stop([server, *clients])
    line = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()][-1]
    return float(line["round_seconds"]), peak


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_exhaust_a_real_round_completes_on_time_beside_600_slow_connections(tmp_path):
    nginx_or_skip()
    quiet, _ = one_site_round(tmp_path / "quiet", 0)
    loaded, peak = one_site_round(tmp_path / "loaded", 600)
    print(f"round without load {quiet:.1f} s, beside 600 slow connections {loaded:.1f} s; SuperLink peak {peak} KiB")
    assert loaded < 2 * quiet + 10  # on time: the slow connections cost the real site nothing that matters
    assert 0 < peak < 1024 * 1024  # the SuperLink stayed under 1 GiB (no body reached it)
