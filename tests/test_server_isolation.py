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
        server.terminate()
        server.wait(timeout=60)
