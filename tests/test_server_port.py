"""`server` refuses a taken port before writing anything, and knows whose listener it dialled."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

from server.cli import main as server_main
from shared.base.processes import owns_listener

FEDERATION = Path(__file__).resolve().parents[1] / "deploy" / "federations" / "pool-fed.toml"


def _listener() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)  # as gRPC's servers do: a second one could share it
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_a_taken_port_is_one_line_and_nothing_is_written(tmp_path, capsys):
    stale, port = _listener()
    with stale:
        run = tmp_path / "run"
        code = server_main(
            ["--federation", "deploy/federations/pool-fed.toml", "--run-dir", str(run), "--port", str(port)]
        )
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and f"port {port} on 127.0.0.1 is in use" in err
    assert not run.exists()


def test_owns_listener_tells_whose_socket_listens():
    s, port = _listener()
    with s:
        assert owns_listener(os.getpid(), port) is True
        other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            assert owns_listener(other.pid, port) is False
        finally:
            other.kill()
            other.wait()
