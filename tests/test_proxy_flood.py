"""One address that floods the sites' port with connections that never become requests (silent ones,
half-sent headers, idle keep-alives), more of them than nginx has connections, does not hold the port:
the door in front of nginx (server/proxy.py) admits PER_ADDRESS of them, and a real site on another
address runs a whole round within twice its unloaded time."""

from __future__ import annotations

import contextlib
import json
import resource
import socket
import threading
import time
from pathlib import Path

import pytest
from test_control_api import nginx_or_skip
from test_exhaust import vm_hwm_kib

from server.proxy import PER_ADDRESS, WORKER_CONNECTIONS, fleet_routes

KINDS = (
    b"",  # connects and sends nothing
    b"POST " + fleet_routes()[0].encode() + b" HTTP/1.1\r\nHost: x\r\n",  # half a request header
    b"GET /x HTTP/1.1\r\nHost: x\r\n\r\n",  # one whole (refused) request, then idle in keep-alive
)


SETTLED = 2.0  # seconds: a server that drops a connection has done so by then, even on a loaded machine


class Flood(threading.Thread):
    """Keeps up to `target` connections from `source` open on the port, opening at most `rate` a second,
    each of one of `KINDS`; `held` is the most that were open at once (not closed or reset by the
    server) at least `SETTLED` seconds after they were opened: those the server took and kept."""

    def __init__(self, port: int, source: str, target: int, rate: int) -> None:
        super().__init__(daemon=True)
        self.port, self.source, self.target, self.rate = port, source, target, rate
        self.sockets: list[tuple[socket.socket, float]] = []
        self.held = self.opened = 0
        self.stopping = threading.Event()

    def open_one(self) -> None:
        s = socket.socket()
        try:
            s.bind((self.source, 0))
            s.settimeout(1.0)
            s.connect(("127.0.0.1", self.port))
            s.sendall(KINDS[self.opened % len(KINDS)])
            s.setblocking(False)
        except OSError:  # refused, reset, no port left: the next try is a new connection
            s.close()
            return
        self.opened += 1
        self.sockets.append((s, time.monotonic()))

    def sweep(self) -> None:
        """Drop the connections the server has closed or reset; read and discard what it answered."""
        kept = []
        for s, opened in self.sockets:
            try:
                if s.recv(65536) == b"":
                    s.close()
                    continue
            except BlockingIOError:
                pass
            except OSError:
                s.close()
                continue
            kept.append((s, opened))
        self.sockets = kept
        settled = time.monotonic() - SETTLED
        self.held = max(self.held, sum(opened < settled for _, opened in kept))

    def run(self) -> None:
        while not self.stopping.is_set():
            started = time.monotonic()
            for _ in range(max(0, min(self.rate // 4, self.target - len(self.sockets)))):
                self.open_one()
            self.sweep()
            self.stopping.wait(max(0.0, 0.25 - (time.monotonic() - started)))

    def stop(self) -> None:
        self.stopping.set()
        self.join(timeout=30)
        for s, _ in self.sockets:
            s.close()


def round_beside(tmp_path: Path, flood_target: int) -> tuple[float, int, int]:
    """A real 1-site, 1-round tiny federation, the site on 127.0.0.1, while 127.0.0.2 floods the port
    with up to `flood_target` connections: (the round's seconds from the server's log, the most flood
    connections held open at once, the SuperLink's peak KiB)."""
    from process_table import servers_children
    from test_exhaust import one_site_server
    from test_federation_e2e import start_clients, stop

    server, port, run = one_site_server(tmp_path)
    flood, clients, peak = Flood(port, "127.0.0.2", flood_target, rate=500), [], 0
    try:
        deadline = time.monotonic() + 180
        while not (run / "flwr-app").exists():  # the proxy is up and checked
            assert server.poll() is None and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.2)
        if flood_target:
            flood.start()
            time.sleep(15)  # past nginx's header timeout: the flood is at its height before the site comes
        link = next(p for p, c in servers_children(run).items() if b"flower-superlink" in c)
        clients = start_clients(tmp_path, port, n=1)
        deadline = time.monotonic() + 600
        while server.poll() is None:
            assert time.monotonic() < deadline, "the round did not finish"
            with contextlib.suppress(OSError):
                peak = max(peak, vm_hwm_kib(link))
            time.sleep(0.5)
        assert server.returncode == 0
    finally:
        if flood_target:
            flood.stop()
        stop([server, *clients])
    line = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()][-1]
    return float(line["round_seconds"]), flood.held, peak


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_flood_from_one_address_past_nginxs_connections_leaves_another_a_round_on_time(tmp_path):
    nginx_or_skip()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = WORKER_CONNECTIONS + 400  # more than nginx could ever hold, let alone PER_ADDRESS
    if hard < target + 1024:
        pytest.skip(f"this process may open {hard} files; the flood needs {target + 1024}")
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    try:
        quiet, _, _ = round_beside(tmp_path / "quiet", 0)
        loaded, held, peak = round_beside(tmp_path / "loaded", target)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    print(
        f"round alone {quiet:.1f} s; beside a flood of up to {target} connections from another address "
        f"{loaded:.1f} s, of which it held {held} open at once; SuperLink peak {peak} KiB"
    )
    assert held <= PER_ADDRESS  # the door's cap
    assert loaded < 2 * quiet + 10  # on time: the flood cost the other address nothing that matters
