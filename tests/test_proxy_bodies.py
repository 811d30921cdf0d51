"""What a caller without a site's key costs the server through the sites' port (a real `server` with TLS
and SuperNode authentication): made-up Flower signature headers never reach the SuperLink, and slow
11 MiB bodies from one address are buffered at most PUSHES_PER_ADDRESS at a time, so the disk they
take and the SuperLink's memory stay bounded (server/proxy.py)."""

from __future__ import annotations

import contextlib
import os
import socket
import ssl
import subprocess
import sys
import threading
import time
from base64 import b64encode
from pathlib import Path

import pytest
from test_control_api import nginx_or_skip
from test_deploy import server_tls_args
from test_exhaust import vm_hwm_kib

from server.proxy import DENIED, PUSH_OBJECT, PUSHES_PER_ADDRESS, SIGNED, fleet_routes, temp_folder, throwaway_signature
from shared.federation.transport import spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
MIB = 2**20
ATTACKER = "127.0.0.2"


def tls_server(tmp_path: Path) -> tuple[subprocess.Popen, int, Path, Path]:
    """`server` with TLS and one registered site key, waiting for its site: (it, its port, run dir, CA)."""
    tls = tmp_path / "tls"
    subprocess.run(
        [sys.executable, "-m", "deploy.certs", "--out", str(tls), "--san", "localhost", "--san", "127.0.0.1"]
        + ["--site", "a"],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    fed, port, run = tmp_path / "one.toml", spare_loopback_port(), tmp_path / "run"
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 1\nmin_clients = 1\nround_timeout = 600\neval_every = 0\n')
    argv = [str(BIN / "server"), "--federation", str(fed), "--run-dir", str(run), "--port", str(port)]
    argv += server_tls_args(tls)
    server = subprocess.Popen(
        [*argv, "--site-key", str(tls / "sites/a.pub")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 240
    while not (run / "flwr-app").exists():  # the proxy was checked and the run is being submitted
        assert server.poll() is None and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.5)
    return server, port, run, tls / "ca.crt"


def fleet_requests_seen(run: Path) -> int:
    """Fleet API requests the SuperLink answered so far (its access log, in superlink.log)."""
    return sum('"POST /v1/fleet/' in line for line in (run / "superlink.log").read_text(errors="replace").splitlines())


def post_from(source: str, url: str, ca: Path, headers: dict[str, str]) -> tuple[int, dict[str, str]]:
    import httpx

    transport = httpx.HTTPTransport(local_address=source, verify=ssl.create_default_context(cafile=str(ca)))
    with httpx.Client(transport=transport, timeout=30) as client:
        reply = client.post(url, content=b"", headers={"Content-Type": "application/protobuf", **headers})
        return reply.status_code, {k.lower(): v for k, v in reply.headers.items()}


def forgeries() -> list[dict[str, str]]:
    """Header sets a caller without a key might send: made-up values, and real ones with one part broken."""
    real = throwaway_signature()
    key, signature, stamp = (real[h] for h in SIGNED)
    return [
        dict.fromkeys(SIGNED, "0"),
        dict(zip(SIGNED, ("a" * 288, "b" * 136, "2026-01-01T00:00:00+00:00"), strict=True)),
        {**real, SIGNED[0]: b64encode(b"-----BEGIN PUBLIC KEY-----\n<script>").decode()},
        {**real, SIGNED[1]: "M" + "%" * 135},
        {**real, SIGNED[2]: stamp + "; rm -rf /"},
        {**real, SIGNED[1]: signature[:-4] + "!!!!"},
        {SIGNED[0]: key, SIGNED[1]: signature},
    ]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_forged_signature_headers_stop_at_the_proxy_and_slow_bodies_stay_bounded(tmp_path):
    nginx_or_skip()
    server, port, run, ca = tls_server(tmp_path)
    try:
        url = f"https://127.0.0.1:{port}{fleet_routes()[0]}"
        before = fleet_requests_seen(run)
        for forged in forgeries():
            status, headers = post_from(ATTACKER, url, ca, forged)
            assert status == 403 and headers.get(DENIED.lower()) == "unsigned", forged
        time.sleep(1)
        assert fleet_requests_seen(run) == before  # none reached the SuperLink
        # the probe can fail: a real signature, by a key no site has, does reach the SuperLink (refused there)
        status, headers = post_from(ATTACKER, url, ca, throwaway_signature())
        assert DENIED.lower() not in headers and status == 401, status  # the SuperLink's signature check
        time.sleep(1)
        assert fleet_requests_seen(run) == before + 1
        disk, link_kib, nginx_kib = slow_bodies(run, port, ca, count=24)
    finally:
        server.terminate()
        server.wait(timeout=60)
    print(
        f"24 slow 11 MiB bodies from one address: disk buffered at most {disk / MIB:.1f} MiB, SuperLink peak "
        f"{link_kib[1] / 1024:.0f} MiB (was {link_kib[0] / 1024:.0f}), nginx's worker {nginx_kib[1] / 1024:.0f} MiB "
        f"(was {nginx_kib[0] / 1024:.0f})"
    )
    body_cap = 11 * MIB
    assert disk <= PUSHES_PER_ADDRESS * body_cap  # never more than the pushes admitted at once
    assert link_kib[1] - link_kib[0] <= 3 * PUSHES_PER_ADDRESS * body_cap // 1024  # each parsed at most ~3 times over
    assert nginx_kib[1] - nginx_kib[0] <= 64 * 1024  # bodies past 256 KiB go to the (bounded) disk


def slow_body(port: int, ca: Path, size: int, stop: threading.Event) -> None:
    """One push-object from ATTACKER with a real-looking signature, its body sent 256 KiB every 0.25 s."""
    context = ssl.create_default_context(cafile=str(ca))
    route = next(r for r in fleet_routes() if r.endswith("/" + PUSH_OBJECT))
    head = f"POST {route} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/protobuf\r\n"
    head += "".join(f"{k}: {v}\r\n" for k, v in throwaway_signature().items())
    head += f"Content-Length: {size}\r\n\r\n"
    with contextlib.suppress(OSError), socket.socket() as raw:
        raw.bind((ATTACKER, 0))
        raw.connect(("127.0.0.1", port))
        with context.wrap_socket(raw, server_hostname="127.0.0.1") as s:
            s.sendall(head.encode())
            sent, piece = 0, os.urandom(256 * 1024)
            while sent < size and not stop.is_set():
                s.sendall(piece[: size - sent])
                sent += len(piece)
                time.sleep(0.25)
            s.settimeout(120)
            s.recv(200)  # the answer: 503 at once past the cap, else the SuperLink's 401 once the body is in


def buffered(worker: int, folder: Path) -> int:
    """Bytes in the body files nginx's worker has open under `folder` (nginx unlinks a temporary file as
    soon as it makes it: it is found through the worker's descriptors, not in the folder)."""
    total = 0
    for fd in Path(f"/proc/{worker}/fd").iterdir():
        with contextlib.suppress(OSError):
            if os.readlink(fd).startswith(str(folder)):
                total += fd.stat().st_size
    return total


def slow_bodies(run: Path, port: int, ca: Path, count: int) -> tuple[int, tuple[int, int], tuple[int, int]]:
    """`count` slow bodies of 11 MiB less a little at once: (the most bytes buffered on disk at one time,
    the SuperLink's and nginx's worker's peak KiB before and after)."""
    from process_table import descendants, servers_children

    link = next(p for p, c in servers_children(run).items() if b"flower-superlink" in c)
    master = int((run / "proxy" / "nginx.pid").read_text())
    worker = next(iter(descendants(master)))
    start = (vm_hwm_kib(link), vm_hwm_kib(worker))
    buffers = temp_folder((run / "proxy").resolve()) / "client_body"
    stop = threading.Event()
    threads = [threading.Thread(target=slow_body, args=(port, ca, 11 * MIB - 4096, stop)) for _ in range(count)]
    for t in threads:
        t.start()
    disk, deadline = 0, time.monotonic() + 300
    while any(t.is_alive() for t in threads) and time.monotonic() < deadline:
        disk = max(disk, buffered(worker, buffers))
        time.sleep(0.2)
    stop.set()
    for t in threads:
        t.join(timeout=60)
    return disk, (start[0], vm_hwm_kib(link)), (start[1], vm_hwm_kib(worker))
