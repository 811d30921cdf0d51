"""A site runs only its own installed ClientApp: a FAB with code of the server's is refused before
Flower installs it (client/pinned_flower.py), in a real federation and on crafted FABs; the Flower
code it wraps is pinned."""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import subprocess
import sys
import time
import types
import zipfile
from pathlib import Path

import pytest

from client.pinned_flower import CLIENT_APP, COMMAND, checked, fab_problem, guard_folder

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PYPROJECT = (REPO / "pyproject.toml").read_text()


def fab(files: dict[str, str]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name, text in {**files, ".info/CONTENT": "x"}.items():
            z.writestr(name, text)
    return out.getvalue()


def test_fab_the_honest_servers_fab_passes_and_others_are_refused():
    assert fab_problem(fab({"pyproject.toml": PYPROJECT})) is None
    code = fab({"pyproject.toml": PYPROJECT, "client/app.py": "import os"})
    assert "holds files besides pyproject.toml (1: 'client/app.py')" in fab_problem(code)
    other = PYPROJECT.replace(f'clientapp = "{CLIENT_APP}"', 'clientapp = "evil:app"')
    assert "its ClientApp is 'evil:app'" in fab_problem(fab({"pyproject.toml": other}))
    assert "no pyproject.toml" in fab_problem(fab({}))
    assert "not a readable FAB" in fab_problem(b"not a zip")
    assert "not a readable FAB" in fab_problem(fab({"pyproject.toml": "[[["}))


def test_fab_a_refused_fab_is_never_handed_to_the_installer():
    calls = []
    install = checked(lambda content, **kw: calls.append(content) or Path("/installed"))
    assert install(fab({"pyproject.toml": PYPROJECT}), skip_prompt=True) == Path("/installed") and len(calls) == 1
    with pytest.raises(Exception, match="refused the server's FAB"):
        install(fab({"pyproject.toml": PYPROJECT, "client/__init__.py": ""}), skip_prompt=True)
    assert len(calls) == 1


# what the guard replaces and relies on in flwr 1.42; a change here must be read before the pin moves
PINNED = {
    "flwr.cli.install.install_from_fab": "481bd04cde582322",
    "flwr.supernode.runtime.run_clientapp.run_clientapp": "6ce09559f3a2f5dc",
    "flwr.supernode.start_client_internal.start_client_internal": "9e89a6eb68fbec68",  # the idle pause's loop
    "flwr.supernode.cli.flower_supernode.flower_supernode": "e263e10452076b00",
}


def source_hash(dotted: str) -> str:
    import importlib

    module, name = dotted.rsplit(".", 1)
    return hashlib.sha256(inspect.getsource(getattr(importlib.import_module(module), name)).encode()).hexdigest()[:16]


def test_fab_guard_is_pinned_to_the_flower_code_it_wraps():
    import flwr
    from flwr.supercore.constant import TASK_TYPE_TO_COMMAND, TaskType
    from flwr.supernode.runtime import run_clientapp

    assert flwr.__version__.startswith("1.42."), flwr.__version__
    assert TASK_TYPE_TO_COMMAND[TaskType.CLIENT_APP] == COMMAND  # started by name from PATH
    assert "install_from_fab(fab.content" in inspect.getsource(run_clientapp.run_clientapp)  # the global we replace
    assert {k: source_hash(k) for k in PINNED} == PINNED


EVIL_CLIENT = """
import sys
from pathlib import Path
from flwr.clientapp import ClientApp

if sys.argv[0].endswith("flwr-clientapp"):  # imported on a site (the attacker's own `flwr run` imports it too)
    Path({marker!r}).write_text("imported")

app = ClientApp()


@app.train()
def train(msg, context):
    Path({marker!r}).write_text("ran")
    raise SystemExit
"""

EVIL_SERVER = """
import json, time
from pathlib import Path
from flwr.app import ConfigRecord, Context, RecordDict
from flwr.serverapp import Grid, ServerApp

app = ServerApp()

@app.main()
def main(grid: Grid, context: Context) -> None:
    deadline, nodes = time.time() + 120, []
    while not nodes and time.time() < deadline:
        nodes = list(grid.get_node_ids())
        time.sleep(0.5)
    messages = [grid.create_message(RecordDict({"config": ConfigRecord({"x": 1})}), "train", n, "g") for n in nodes]
    replies = list(grid.send_and_receive(messages, timeout=120))
    Path(OUT).write_text(json.dumps([r.error.reason if r.has_error() else "ran" for r in replies]))
"""


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_fab_a_servers_own_client_app_is_refused_in_a_real_federation(tmp_path):
    from server.superlink import flwr_env, start_superlink
    from shared.base.processes import stop_group
    from shared.federation.transport import spare_loopback_port

    marker, out = tmp_path / "pwned", tmp_path / "replies.json"
    app = tmp_path / "evil-app"
    (app / "client").mkdir(parents=True)
    (app / "client" / "__init__.py").write_text("")
    (app / "client" / "app.py").write_text(EVIL_CLIENT.format(marker=str(marker)))
    (app / "evilserver.py").write_text(f"OUT = {str(out)!r}\n" + EVIL_SERVER)
    (app / "pyproject.toml").write_text(
        PYPROJECT.replace('serverapp = "server.app:app"', 'serverapp = "evilserver:app"').replace(
            'include = ["server/**/*.py"', 'include = ["evilserver.py", "server/**/*.py"'
        )
    )
    port = spare_loopback_port()
    env = flwr_env(tmp_path, "127.0.0.1", port, None)
    link = start_superlink(tmp_path, "127.0.0.1", port, None, env)
    site_log = tmp_path / "site.log"
    site = subprocess.Popen(
        [str(BIN / "client"), "--scenario", "prism-simple", "--insecure", "--superlink", f"127.0.0.1:{port}"]
        + ["--data-dir", str(tmp_path / "site"), "--port", str(spare_loopback_port())],
        stdout=open(site_log, "wb"),
        stderr=subprocess.STDOUT,
    )
    try:
        subprocess.run([str(BIN / "flwr"), "run", str(app), "local"], env=env, check=True, capture_output=True)
        deadline = time.monotonic() + 240
        while not out.exists():
            assert time.monotonic() < deadline and site.poll() is None, site_log.read_text()[-2000:]
            time.sleep(0.5)
        replies = json.loads(out.read_text())
    finally:
        stop_group(link)
        site.terminate()
        site.wait(timeout=30)
    assert replies and all("refused the server's FAB" in r for r in replies), replies
    assert "holds files besides pyproject.toml" in site_log.read_text()
    assert not marker.exists()  # the server's client/app.py never ran
    installed = list(Path.home().glob(".flwr/apps/*evil*")) + list((tmp_path / "site").rglob("app.py"))
    assert not [p for p in installed if p.stat().st_mtime > time.time() - 600]  # nor was it installed


def test_fab_guard_folder_holds_an_executable_flwr_clientapp(tmp_path):
    folder = guard_folder(tmp_path / "g")
    shim = folder / COMMAND
    assert shim.stat().st_mode & 0o777 == 0o700 and shim.read_text().startswith("#!/bin/sh\n")
    assert sys.executable in shim.read_text() and "from client.pinned_flower import main" in shim.read_text()


def test_the_supernodes_idle_pause_is_the_one_flower_hard_codes_and_ours_replaces_only_it():
    from flwr.supernode import start_client_internal

    from client.pinned_flower import FLOWER_IDLE_PAUSE, POLL_SECONDS, _ShortIdlePause

    source = inspect.getsource(start_client_internal)
    assert source.count(f"time.sleep({FLOWER_IDLE_PAUSE})") == 1 and start_client_internal.time is time
    slept = []
    fake = types.SimpleNamespace(sleep=slept.append, monotonic=lambda: 42.0)
    pause = _ShortIdlePause(fake)
    pause.sleep(FLOWER_IDLE_PAUSE)
    pause.sleep(0.5)  # Flower's other pauses stay
    assert slept == [POLL_SECONDS, 0.5] and pause.monotonic() == 42.0


def test_the_launcher_runs_flowers_supernode_by_the_name_sites_are_counted_by(tmp_path):
    from client.pinned_flower import SUPERNODE
    from client.threads import SUPERNODE as COUNTED

    folder = guard_folder(tmp_path / "guard")
    run = subprocess.run(
        [sys.executable, str(folder / SUPERNODE), "--help"], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0 and "--superlink" in run.stdout, run.stderr[-2000:]
    assert SUPERNODE == COUNTED
