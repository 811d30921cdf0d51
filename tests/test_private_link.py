"""Flower's local APIs live in a private network (shared/base/private_net.py) that another user of the
machine cannot reach: checked from a second uid, against a baseline where the same probe does
reach a loopback listener (so the probe can fail)."""

from __future__ import annotations

import multiprocessing
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from process_table import descendants

from shared.base.private_net import entering, start_relay
from shared.federation.transport import spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
NOBODY = 65534
OTHER = 4242  # a second user: not nobody, whom nginx's workers run as (as root) and who may use the socket
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="namespaces are Linux's")
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="becoming a second uid needs root")


def _probe(port: int, sock: str | None, netns_of: int | None, uid: int, out) -> None:
    """In a forked child, as `uid`: what reaches the API (a TCP connect, the Unix socket, setns)."""
    os.setgroups([])
    os.setgid(uid)
    os.setuid(uid)
    found = {}
    try:  # a plain connect: as another user, the stdlib could not import what getaddrinfo loads lazily
        with socket.socket() as s:
            s.settimeout(2)
            s.connect(("127.0.0.1", port))
        found["tcp"] = "connected"
    except OSError as e:
        found["tcp"] = type(e).__name__
    if sock is not None:
        try:
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(sock)
            found["unix"] = "connected"
        except OSError as e:
            found["unix"] = type(e).__name__
    if netns_of is not None:
        try:
            entering(netns_of)()
            found["setns"] = "entered"
        except OSError as e:
            found["setns"] = type(e).__name__
    out.put(found)


def probe_as(uid: int, port: int, sock: str | None = None, netns_of: int | None = None) -> dict[str, str]:
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_probe, args=(port, sock, netns_of, uid, out))
    child.start()
    child.join(timeout=30)
    return out.get(timeout=5)


def listener_inside(relay_pid: int, port: int) -> subprocess.Popen:
    code = f"import socket,time; s=socket.create_server(('127.0.0.1',{port})); print('up',flush=True); time.sleep(60)"
    proc = subprocess.Popen(
        [sys.executable, "-c", code], preexec_fn=entering(relay_pid), stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


@pytest.mark.slow
def test_a_relay_is_the_only_way_into_its_network(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir(mode=0o700)
    port = spare_loopback_port()
    relay = start_relay(["--listen-unix", str(folder / "api.sock"), "--to-tcp", f"127.0.0.1:{port}"], tmp_path / "log")
    inside = listener_inside(relay.pid, port)
    try:
        assert os.readlink(f"/proc/{relay.pid}/ns/net") != os.readlink("/proc/self/ns/net")
        with pytest.raises(OSError):  # nothing listens on the host's loopback
            socket.create_connection(("127.0.0.1", port), timeout=2)
        with socket.socket(socket.AF_UNIX) as s:  # the socket reaches the listener inside
            s.connect(str(folder / "api.sock"))
            s.sendall(b"x")
    finally:
        inside.kill()
        relay.terminate()
        assert relay.wait(timeout=10) == 0


@pytest.mark.slow
def test_the_proxy_relay_answers_connect_to_its_one_address_only(tmp_path):
    target = socket.create_server(("127.0.0.1", 0))
    port = target.getsockname()[1]
    relay = start_relay(
        [
            "--outside",
            "--listen-unix",
            str(tmp_path / "out.sock"),
            "--to-tcp",
            f"127.0.0.1:{port}",
            "--connect-only",
            f"127.0.0.1:{port}",
        ],
        tmp_path / "log",
    )
    try:
        for asked, reply in ((f"127.0.0.1:{port}", b"HTTP/1.1 200"), ("10.1.2.3:443", b"HTTP/1.1 403")):
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(str(tmp_path / "out.sock"))
                s.sendall(f"CONNECT {asked} HTTP/1.1\r\nHost: {asked}\r\n\r\n".encode())
                assert s.recv(100).startswith(reply)
                if reply.endswith(b"200"):
                    s.sendall(b"through")
                    conn, _ = target.accept()
                    assert conn.recv(7) == b"through"
                    conn.close()
    finally:
        relay.terminate()
        relay.wait(timeout=10)
        target.close()


@pytest.mark.slow
@as_root
def test_unprivileged_the_same_network_can_be_made(tmp_path):
    """What a non-root user gets: the namespace made by nobody, who has no right to any other."""
    os.chown(tmp_path, NOBODY, NOBODY)
    code = (
        "import os,sys; sys.path.insert(0, sys.argv[1]);"
        "from shared.base.private_net import make_private; make_private(); import socket;"
        "s=socket.create_server(('127.0.0.1',0)); socket.create_connection(s.getsockname()).close(); print(os.getuid())"
    )
    out = subprocess.run(
        ["/usr/bin/env", "-i", "/usr/bin/python3", "-c", code, str(REPO)],
        capture_output=True,
        text=True,
        timeout=30,
        user=NOBODY,
        group=NOBODY,
        extra_groups=[],
    )
    if out.returncode != 0 and "No such file" in out.stderr:
        pytest.skip("no system python3 that nobody may run")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(NOBODY)


def _serving(tmp_path: Path, isolate: str) -> tuple[subprocess.Popen, int, int]:
    """`server` waiting for its sites: (it, its SuperLink's pid, the SuperLink's port)."""
    run = tmp_path / "run"
    argv = [str(BIN / "server"), "--federation", str(REPO / "deploy/federations/pool-fed.toml"), "--run-dir", str(run)]
    server = subprocess.Popen(
        [*argv, "--port", str(spare_loopback_port()), "--isolate", isolate],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (run / "flwr-app").exists():
        assert server.poll() is None, server.stderr.read() if server.stderr else ""
        assert time.monotonic() < deadline, "the server never submitted its run"
        time.sleep(0.2)
    link = next(p for p, c in descendants(server.pid).items() if b"flower-superlink" in c)
    config = (run / "flwr-home" / "config.toml").read_text()
    port = int(config.split('address = "', 1)[1].split('"', 1)[0].rsplit(":", 1)[1])
    return server, link, port


@as_root
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_another_user_cannot_reach_the_superlink(tmp_path):
    server, link, port = _serving(tmp_path / "private", "yes")
    try:
        relay = next(p for p, c in descendants(server.pid).items() if b"shared.base.private_net" in c)
        conf = (tmp_path / "private" / "run" / "proxy" / "nginx.conf").read_text()
        sock = conf.split("http://unix:", 1)[1].split(":/", 1)[0]  # where nginx reaches the SuperLink
        assert Path(sock).is_socket()
        assert os.readlink(f"/proc/{link}/ns/net") == os.readlink(f"/proc/{relay}/ns/net")
        assert os.readlink(f"/proc/{link}/ns/net") != os.readlink("/proc/self/ns/net")
        seen = probe_as(OTHER, port, sock, link)
        assert seen == {"tcp": "ConnectionRefusedError", "unix": "PermissionError", "setns": "PermissionError"}
        assert probe_as(0, port)["tcp"] == "ConnectionRefusedError"  # not even this user, outside the network
    finally:
        server.terminate()
        assert server.wait(timeout=30) == 143
    # the baseline: the same probe reaches a SuperLink on the host's loopback
    server, link, port = _serving(tmp_path / "loopback", "no")
    try:
        assert probe_as(OTHER, port) == {"tcp": "connected"}
    finally:
        server.terminate()
        server.wait(timeout=30)


def _supernode(client: subprocess.Popen, port: int, timeout: float = 120) -> int:
    """The client's flower-supernode, once its Runtime API listens on `port` (in its own network)."""
    from shared.base.processes import owns_listener

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert client.poll() is None, "the client ended"
        for pid, cmd in descendants(client.pid).items():
            if b"flower-supernode" in cmd and owns_listener(pid, port, netns_of=pid):
                return pid
        time.sleep(0.3)
    raise AssertionError("the SuperNode never listened")


@as_root
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_another_user_cannot_reach_a_sites_supernode(tmp_path):
    from test_federation_e2e import start_clients, start_server, stop

    port = spare_loopback_port()
    server = start_server(tmp_path, port, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [server]
    try:
        for isolate, seen in (("yes", "ConnectionRefusedError"), ("no", "connected")):
            client = start_clients(tmp_path / isolate, port, n=1, site_args=[["--isolate", isolate]])[0]
            procs.append(client)
            runtime = int(client.args[client.args.index("--port") + 1])
            node = _supernode(client, runtime)
            private = os.readlink(f"/proc/{node}/ns/net") != os.readlink("/proc/self/ns/net")
            assert private == (isolate == "yes")
            found = probe_as(OTHER, runtime, netns_of=node if private else None)
            assert found["tcp"] == seen
            if private:
                assert found["setns"] == "PermissionError"
                way_out = next(Path("/tmp").glob("fedgrasp-node-*/out.sock"))
                assert probe_as(OTHER, runtime, sock=str(way_out))["unix"] == "PermissionError"
            client.terminate()
            assert client.wait(timeout=30) == 143
    finally:
        stop(procs)


def test_a_shared_package_in_the_working_directory_is_not_what_the_relay_runs(tmp_path, monkeypatch):
    """The relay and the namespace probe are `python -P -m ...`: a `shared/` in the folder the server was started
    from (a user's checkout, a download) is not imported in its place; without -P the probe below would fail on it."""
    from shared.base.private_net import can_make_private

    decoy = tmp_path / "shared" / "base"
    decoy.mkdir(parents=True)
    (tmp_path / "shared" / "__init__.py").write_text("raise SystemExit('the decoy shared package was imported')\n")
    (decoy / "__init__.py").write_text("")
    monkeypatch.chdir(tmp_path)
    assert "decoy" not in (can_make_private() or "")
    plain = subprocess.run([sys.executable, "-m", "shared.base.private_net", "--probe"], capture_output=True, text=True)
    assert "decoy" in plain.stderr  # the same child without -P: the baseline, so the check above can fail
