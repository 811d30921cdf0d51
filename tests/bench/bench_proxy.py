"""What the sites' port holds (`make bench`): requests per second through nginx to a real SuperLink,
alone and beside 600 slow connections from another loopback address, and the SuperLink's peak
memory meanwhile. Bounded: 2,000 requests per phase, on 127.0.0.1 only.

Each request is a POST of a small body to a Fleet route, with signature headers of the right names
(the SuperLink answers it with an error: what is measured is the path, not a site's work).
The figures go to stdout and to bench-results/proxy.md (or $FEDGRASP_BENCH_OUT).
"""

from __future__ import annotations

import os
import socket
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_exhaust import slow_connections, vm_hwm_kib  # noqa: E402

OUT = Path(os.environ.get("FEDGRASP_BENCH_OUT", Path(__file__).resolve().parents[2] / "bench-results"))
# benchkit.SMOKE's switch, read here without benchkit (it loads torch, which nothing here needs): a smoke run
# sends a few requests each phase beside a few slow connections of each kind, only to show the path still works
SMOKE = os.environ.get("FEDGRASP_BENCH_SMOKE") == "1"
REQUESTS, WORKERS = (40, 4) if SMOKE else (2000, 8)
SLOW = 10 if SMOKE else 300  # slow connections of each kind (headers never finished, bodies never finished)


def requests_per_second(port: int) -> float:
    import httpx

    from server.proxy import SIGNED, fleet_routes

    url = f"http://127.0.0.1:{port}{fleet_routes()[0]}"
    headers = {"Content-Type": "application/protobuf", **dict.fromkeys(SIGNED, "0")}

    def batch(n: int) -> int:
        with httpx.Client(timeout=10) as client:
            return sum(client.post(url, content=b"x" * 64, headers=headers).status_code < 500 for _ in range(n))

    start = time.perf_counter()
    with ThreadPoolExecutor(WORKERS) as pool:
        answered = sum(pool.map(batch, [REQUESTS // WORKERS] * WORKERS))
    assert answered == REQUESTS
    return REQUESTS / (time.perf_counter() - start)


@pytest.mark.timeout(600)
def test_proxy_throughput_and_superlink_memory_under_slow_connections(tmp_path):
    from server.proxy import find_nginx, start_proxy
    from server.superlink import flwr_env, start_superlink
    from shared.base.processes import stop_group
    from shared.federation.transport import spare_loopback_port

    find_nginx()
    link_port, port = spare_loopback_port(), spare_loopback_port()
    link = start_superlink(tmp_path, "127.0.0.1", link_port, None, flwr_env(tmp_path, "127.0.0.1", link_port, None))
    proxy = start_proxy(tmp_path, "127.0.0.1", port, link_port, None)
    held: list[socket.socket] = []
    try:
        quiet = requests_per_second(port)
        quiet_peak = vm_hwm_kib(link.pid)
        held = slow_connections(port, SLOW, "127.0.0.2", False) + slow_connections(port, SLOW, "127.0.0.2", True)
        loaded = requests_per_second(port)
        peak = vm_hwm_kib(link.pid)
    finally:
        for s in held:
            s.close()
        stop_group(proxy)
        stop_group(link)
    lines = [
        "## The sites' port: nginx + SuperLink on loopback",
        "",
        f"{REQUESTS} small signed POSTs to a Fleet route, {WORKERS} clients at once (`tests/bench/bench_proxy.py`).",
        "",
        "| phase | requests/s | SuperLink peak RSS MiB |",
        "|---|---:|---:|",
        f"| alone | {quiet:.0f} | {quiet_peak / 1024:.0f} |",
        f"| beside {2 * SLOW} slow connections from 127.0.0.2 ({len(held)} opened) | {loaded:.0f} | {peak / 1024:.0f} |",
        "",
    ]
    print("\n".join(lines))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "proxy.md").write_text("\n".join(lines))


@pytest.mark.timeout(900)
def test_proxy_disk_and_superlink_memory_beside_slow_bodies_from_one_address(tmp_path):
    """Slow 11 MiB push-objects from 127.0.0.2 with real-looking signatures, at once, against a real
    `server` with TLS (tests/test_proxy_bodies.py's): the most bytes nginx buffered on disk at one time,
    and the SuperLink's and nginx worker's peak memory before and after."""
    from test_proxy_bodies import MIB, slow_bodies, tls_server

    from server.proxy import PUSHES_PER_ADDRESS, find_nginx

    find_nginx()
    count = PUSHES_PER_ADDRESS + 2 if SMOKE else 24
    server, port, run, ca = tls_server(tmp_path)
    try:
        disk, link, worker = slow_bodies(run, port, ca, count)
    finally:
        server.terminate()
        server.wait(timeout=60)
    lines = [
        "## The sites' port: slow bodies from one address",
        "",
        f"{count} push-objects of 11 MiB from 127.0.0.2, each sent 1 MiB a second, at once "
        f"(nginx admits {PUSHES_PER_ADDRESS} per address; `tests/bench/bench_proxy.py`).",
        "",
        "| what | before | peak |",
        "|---|---:|---:|",
        f"| disk buffered by nginx, MiB | 0 | {disk / MIB:.1f} |",
        f"| SuperLink RSS, MiB | {link[0] / 1024:.0f} | {link[1] / 1024:.0f} |",
        f"| nginx worker RSS, MiB | {worker[0] / 1024:.0f} | {worker[1] / 1024:.0f} |",
        "",
    ]
    print("\n".join(lines))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "proxy-bodies.md").write_text("\n".join(lines))
