"""Where the server's SuperLink may be reached from: never from the host's loopback unless `--isolate no`
says so (a system that cannot make a private network is made here for real: a user namespace whose
limit on nested user namespaces is 0, as a container's seccomp profile or
`kernel.unprivileged_userns_clone=0` gives), and its socket only by the proxy's own nginx workers."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.federation.transport import spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="namespaces are Linux's")
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="mapping the system's users into a namespace needs root")


def without_namespaces(argv: list[str], **popen) -> subprocess.Popen:
    """`argv` started in a user namespace where no further user namespace may be made. As root the
    users 0-65535 are mapped to themselves (nginx's workers can still become nobody); otherwise this
    user becomes root inside (the one id it may map), which may set the limit."""
    # the limit is set by a shell started once the maps are in: capabilities are granted at execve
    limit = 'echo 0 > /proc/sys/user/max_user_namespaces && exec "$@"'
    script = f'read _ && exec sh -c {shlex.quote(limit)} sh "$@"'
    go, signal = os.pipe()  # the child waits on this until its maps are written
    proc = subprocess.Popen(["unshare", "--user", "sh", "-c", script, "sh", *argv], stdin=go, **popen)
    os.close(go)
    own, deadline = os.readlink("/proc/self/ns/user"), time.monotonic() + 30
    while os.readlink(f"/proc/{proc.pid}/ns/user") == own:
        assert time.monotonic() < deadline and proc.poll() is None, "unshare did not make a user namespace"
        time.sleep(0.05)
    uid, gid = os.getuid(), os.getgid()
    users, groups = ("0 0 65536", "0 0 65536") if uid == 0 else (f"0 {uid} 1", f"0 {gid} 1")
    if uid != 0:
        Path(f"/proc/{proc.pid}/setgroups").write_text("deny")  # the kernel's condition for an unprivileged gid_map
    Path(f"/proc/{proc.pid}/uid_map").write_text(users)
    Path(f"/proc/{proc.pid}/gid_map").write_text(groups)
    os.write(signal, b"\n")
    os.close(signal)
    return proc


def server_argv(run: Path, isolate: str) -> list[str]:
    federation = str(REPO / "deploy/federations/pool-fed.toml")
    port = str(spare_loopback_port())
    return [
        str(BIN / "server"),
        "--federation",
        federation,
        "--run-dir",
        str(run),
        "--port",
        port,
        "--isolate",
        isolate,
    ]


@pytest.mark.timeout(180)
@pytest.mark.parametrize("isolate", ["auto", "yes"])
def test_no_private_network_refuses_in_one_line_before_writing(tmp_path, isolate):
    run = tmp_path / "run"
    server = without_namespaces(server_argv(run, isolate), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        out, err = server.communicate(timeout=120)
    finally:
        if server.poll() is None:  # today's fallback would serve on the loopback and wait for its sites
            server.kill()
            server.wait()
    text = err.decode().strip()
    assert server.returncode == 2, text
    assert text.count("\n") == 0 and f"--isolate {isolate}: this system gives no private network" in text
    assert "give --isolate no" in text and "Traceback" not in text
    assert not run.exists()


@as_root
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_isolate_no_serves_on_the_loopback_where_no_private_network_can_be_made(tmp_path):
    run = tmp_path / "run"
    server = without_namespaces(server_argv(run, "no"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while not (run / "flwr-app").exists():  # the SuperLink and the proxy are up: the run is being submitted
            assert server.poll() is None, server.stderr.read().decode() if server.stderr else ""
            assert time.monotonic() < deadline, "the server never submitted its run"
            time.sleep(0.3)
        assert not list(run.glob("private-link.log"))  # it did not try
    finally:
        server.terminate()  # its children stop in turn, each given its grace: minutes on a loaded machine
        try:
            server.wait(timeout=180)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


NOBODY = 65534  # the user and group nginx's workers run as when the server is root (server/proxy.py)


def _ask(sock: str, uid: int, out) -> None:
    """In a forked child, as `uid` (user and group): an HTTP request on the socket, and what came back."""
    import socket

    os.setgroups([])
    os.setgid(uid)
    os.setuid(uid)
    try:
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(10)
            s.connect(sock)
            s.sendall(b"GET /v1/control/list-runs HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
            out.put(s.recv(200))
    except OSError as e:
        out.put(type(e).__name__)


def ask_as(uid: int, sock: str) -> bytes | str:
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_ask, args=(sock, uid, out))
    child.start()
    child.join(timeout=30)
    return out.get(timeout=5)


@as_root
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_superlinks_socket_admits_the_proxys_workers_only(tmp_path):
    """nobody is the workers' own user and group: the socket's permissions let it in, the relay does not."""
    from test_private_link import _serving

    server, _, _ = _serving(tmp_path, "yes")
    try:
        conf = (tmp_path / "run" / "proxy" / "nginx.conf").read_text()
        sock = conf.split("http://unix:", 1)[1].split(":/", 1)[0]  # where nginx reaches the SuperLink
        # closed unanswered (a reset where the request was still unread): the Control API is not reached
        assert ask_as(NOBODY, sock) in (b"", "ConnectionResetError", "BrokenPipeError")
        log = (tmp_path / "run" / "private-link.log").read_text()
        assert f"(uid {NOBODY}): not a child of" in log
        # the workers themselves still pass: the server checked its proxy reaches the Fleet API before
        # submitting, and a Fleet request through the sites' port reaches the SuperLink again now
        from server.proxy import DENIED, fleet_routes, post

        port = int(server.args[server.args.index("--port") + 1])
        status, headers = post(f"http://127.0.0.1:{port}{fleet_routes()[0]}", None)
        assert DENIED.lower() not in headers and status not in (502, 503, 504)
    finally:
        server.terminate()
        assert server.wait(timeout=30) == 143


@pytest.mark.timeout(180)
@pytest.mark.parametrize("isolate", ["auto", "yes"])
def test_a_site_without_a_private_network_refuses_in_one_line(tmp_path, isolate):
    """The site's SuperNode's Runtime API on the host's loopback would be open to every user too."""
    argv = [str(BIN / "client"), "--scenario", "prism-simple", "--superlink", f"127.0.0.1:{spare_loopback_port()}"]
    argv += ["--data-dir", str(tmp_path / "data"), "--isolate", isolate]
    site = without_namespaces(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _, err = site.communicate(timeout=120)
    finally:
        if site.poll() is None:  # the old fallback warned and went on to wait for the server
            site.kill()
            site.wait()
    text = err.decode().strip()
    assert site.returncode == 2, text
    assert text.count("\n") == 0 and f"--isolate {isolate}: this system gives no private network" in text
    assert "give --isolate no" in text and "Traceback" not in text
