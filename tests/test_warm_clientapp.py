"""flwr-clientapp started warm (client/forkserver.py, client/pinned_flower.py): each call still gets a
process of its own, with the caller's arguments, folder, umask, environment and streams, its exit
status and its signals; a caller without the key or from another network is refused; without a
forkserver the command starts cold; and a real federation's sites send the same updates either way."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client
from pathlib import Path

import numpy as np
import pytest

from client.forkserver import KEY, SOCKET, forkserver, namespaces
from client.pinned_flower import CLIENTAPP_IMPORTS, COMMAND, MAIN, guard_folder

TESTS = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent
PROBE = "forkserver_probe:report"  # tests/forkserver_probe.py


@contextmanager
def probe_server(**env: str) -> Iterator[Path]:
    """A forkserver for the probe command that has imported xml.dom.minidom, listening: a launcher
    that came before its socket existed would start cold (on a loaded machine its start takes seconds)."""
    env = {**os.environ, "PYTHONPATH": str(TESTS), "FORKSERVER_ONLY": "x", **env}
    with forkserver(PROBE, ["xml.dom.minidom"], env) as folder:
        yield listening(folder)


def listening(folder: Path) -> Path:
    """`folder` once its forkserver listens (before, a launcher starts cold)."""
    deadline = time.monotonic() + 60
    while not (folder / SOCKET).exists():
        assert time.monotonic() < deadline, "the forkserver never listened"
        time.sleep(0.05)
    return folder


LAUNCH = f"from client.forkserver import launch; launch({PROBE!r}, 'probe')"


def launch(folder: Path, *args: str, cwd: Path | None = None, **popen) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "FORKSERVER_ONLY"}
    env.update(PROBE="from the caller", PYTHONPATH=str(TESTS))
    argv = [sys.executable, "-P", "-c", LAUNCH, str(folder), *args]
    return subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def test_each_call_is_a_child_of_its_own_with_the_callers_state_and_exit_status(tmp_path):
    with probe_server() as folder:
        runs = []
        for code in ("0", "3", "0"):  # in a row: the forkserver goes on serving after each child
            proc = launch(folder, code, "--flag", cwd=tmp_path, preexec_fn=lambda: os.umask(0o027))
            out, err = proc.communicate(timeout=120)
            runs.append((proc.returncode, json.loads(out), err, proc.pid))
    assert [rc for rc, *_ in runs] == [0, 3, 0]
    for _, seen, err, launcher in runs:
        assert seen["argv"][0] == "-c" and seen["argv"][2:] == ["--flag"] and seen["cwd"] == str(tmp_path)
        assert seen["umask"] == 0o027 and seen["probe"] == "from the caller"
        assert seen["forkserver-only"] is None  # the caller's environment, not the forkserver's
        assert seen["preloaded"] and seen["pid"] != launcher  # forked from the forkserver
        assert err == "to stderr\n"  # the caller's stderr: no cold start said, nothing of the forkserver's
    assert len({seen["pid"] for _, seen, _, _ in runs}) == 3


def test_a_signal_to_the_launcher_reaches_the_child(tmp_path):
    with probe_server() as folder:
        proc = launch(folder, "sleep")
        seen = json.loads(proc.stdout.readline())
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        deadline = time.monotonic() + 30
        while Path(f"/proc/{seen['pid']}").exists() and "Z" not in stat(seen["pid"]):
            assert time.monotonic() < deadline
            time.sleep(0.1)
    assert proc.returncode == 1 and "ended without an exit status" in err


def stat(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_a_caller_without_the_key_or_from_another_network_is_refused(tmp_path):
    import socket
    from multiprocessing.reduction import sendfds

    with probe_server() as folder:
        with pytest.raises(AuthenticationError):
            Client(str(folder / SOCKET), family="AF_UNIX", authkey=b"not the key")
        with Client(str(folder / SOCKET), family="AF_UNIX", authkey=(folder / KEY).read_bytes()) as conn:
            request = {"argv": ["x", "0"], "env": {}, "cwd": "/", "umask": 0o22, "namespaces": ["net:[1]"]}
            conn.send(request)
            with socket.socket(fileno=os.dup(conn.fileno())) as sock:
                sendfds(sock, [0, 1, 2])
            status, reason = conn.recv()
        assert status == "refused" and "another network namespace" in reason and namespaces() != ["net:[1]"]
        proc = launch(folder, "0")  # and it goes on serving
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0 and json.loads(out)["preloaded"]


def test_without_a_forkserver_the_launcher_starts_the_command_cold(tmp_path):
    proc = launch(tmp_path, "4")  # a folder without a forkserver
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 4 and not json.loads(out)["preloaded"]
    assert "client: probe starts cold (no forkserver in" in err


@pytest.mark.timeout(300)
def test_a_warm_flwr_clientapp_is_flowers_own_command(tmp_path):
    """The guard's flwr-clientapp through a forkserver of client/pinned_flower.py's `main`: Flower's
    own argument parsing, output and exit status, on the caller's streams."""
    with forkserver(MAIN, CLIENTAPP_IMPORTS, dict(os.environ)) as folder:
        guard = guard_folder(tmp_path / "guard", listening(folder))
        helped = subprocess.run([str(guard / COMMAND), "--help"], capture_output=True, text=True, timeout=120)
        wrong = subprocess.run([str(guard / COMMAND)], capture_output=True, text=True, timeout=120)
    assert helped.returncode == 0 and helped.stdout.startswith(f"usage: {COMMAND}"), helped.stderr
    assert wrong.returncode == 2 and "--token" in wrong.stderr and "starts cold" not in wrong.stderr + helped.stderr
    script = (guard / COMMAND).read_text()
    assert f"{sys.executable} -P -c " in script and f"launch({MAIN!r}, {COMMAND!r})" in script and str(folder) in script


def test_the_forkserver_imports_what_the_client_app_needs_and_starts_no_thread():
    """After CLIENTAPP_IMPORTS, importing client.app (what each child does) imports nothing more;
    torch is not among them (the site worker trains, client/worker.py); no thread runs at a fork."""
    code = (
        "import importlib, sys, threading\n"
        "from client.pinned_flower import CLIENTAPP_IMPORTS\n"
        "for m in CLIENTAPP_IMPORTS: importlib.import_module(m)\n"
        "before = set(sys.modules)\n"
        "import client.app\n"
        "print(sorted(set(sys.modules) - before), 'torch' in sys.modules, threading.active_count())\n"
    )
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split("\n")[0] == "['client.app'] False 1", out.stdout


def recorded_updates(tmp_path: Path, cold: bool, monkeypatch) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    """A real 2-site, 2-round tiny federation (fixed site indices, one thread each); each reply's packed
    weights by (round, site index)."""
    from safetensors.numpy import load_file
    from test_federation_e2e import start_clients, start_server, stop

    from shared.federation.transport import spare_loopback_port

    tmp_path.mkdir()
    port, record = spare_loopback_port(), tmp_path / "updates"
    server = start_server(tmp_path, port, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    with monkeypatch.context() as m:
        m.setenv("FEDGRASP_COLD_CLIENTAPP", "1" if cold else "0")  # the sites' environment (start_clients)
        clients = start_clients(tmp_path, port, record=record, site_index=[0, 1], site_args=[["--threads", "1"]] * 2)
    try:
        out, _ = server.communicate(timeout=840)
    finally:
        stop(clients)
    assert server.returncode == 0, out[-3000:]
    lines = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()][1:]
    site = {c["node"]: c["metrics"]["site-index"] for ln in lines for c in ln["clients"]}
    updates = {}
    for path in record.glob("round-*.safetensors"):
        _, number, node = path.stem.split("-")
        updates[int(number), site[int(node)]] = load_file(path)
    return updates


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_warm_and_cold_sites_send_the_same_updates(tmp_path, monkeypatch):
    """The same federation with the sites' flwr-clientapp started cold (as before the forkserver, and
    Flower's own waits) and warm: every site's reply in every round is the same, bit for bit."""
    cold = recorded_updates(tmp_path / "cold", True, monkeypatch)
    warm = recorded_updates(tmp_path / "warm", False, monkeypatch)
    assert sorted(cold) == sorted(warm) == [(1, 0), (1, 1), (2, 0), (2, 1)]
    for key in cold:
        assert sorted(cold[key]) == sorted(warm[key])
        for name in cold[key]:
            assert np.array_equal(cold[key][name], warm[key][name]), (key, name)
    assert any(not np.array_equal(cold[1, 0][n], cold[1, 1][n]) for n in cold[1, 0])  # the sites differ
