"""A site runs only its own installed ClientApp: a run that is not a ServerApp's, a FAB with code of
the server's, or an app name that is not a plain name is refused before Flower installs anything
(client/pinned_flower.py), in a real federation and on crafted FABs; the Flower code it wraps is pinned."""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import os
import subprocess
import sys
import time
import types
import zipfile
from pathlib import Path

import pytest

from client.pinned_flower import CLIENT_APP, COMMAND, checked, fab_problem, guard_folder, run_problem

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


def test_fab_a_refused_fab_is_never_handed_to_the_installer(tmp_path):
    calls, installed = [], {}
    install = checked(
        lambda content, install_dir, skip_prompt: calls.append(install_dir) or Path("/x"), tmp_path, installed
    )
    honest = fab({"pyproject.toml": PYPROJECT})
    assert install(honest, skip_prompt=True) == Path("/x") and calls == [tmp_path]  # into this process's folder
    assert installed == {hashlib.sha256(honest).hexdigest(): Path("/x")}  # what is loaded, by the FAB's hash
    with pytest.raises(Exception, match="refused the server's FAB"):
        install(fab({"pyproject.toml": PYPROJECT, "client/__init__.py": ""}), skip_prompt=True)
    assert len(calls) == 1


def test_fab_a_name_or_version_that_is_not_a_plain_name_is_refused():
    def project(version: str = "0.1.0", name: str = "fedgrasp") -> bytes:
        text = PYPROJECT.replace('version = "0.1.0"', f"version = {json.dumps(version)}", 1)
        return fab({"pyproject.toml": text.replace('name = "fedgrasp"', f"name = {json.dumps(name)}", 1)})

    for bad in ("0/../../planted", "..", "1.0/x", "", "a" * 101, "1\x1b[2J"):
        assert "its version" in fab_problem(project(version=bad)) and "not a plain name" in fab_problem(project(bad))
    assert "its name" in fab_problem(project(name="x/../y"))
    assert fab_problem(project("1.0.0+local.2")) is None
    run = types.SimpleNamespace(primary_task_type="flwr-serverapp", fab_id="fedgrasp/fedgrasp", fab_version="0.1.0")
    assert run_problem(run) is None and fab_problem(project(), run.fab_id, run.fab_version) is None
    walked = types.SimpleNamespace(**{**vars(run), "fab_version": "0/" + "../" * 9 + "tmp/p"})
    assert "its version" in run_problem(walked)
    assert "another app" in fab_problem(project(), run.fab_id, "0.2.0")  # the run's metadata is the FAB's own
    assert "its publisher" in run_problem(types.SimpleNamespace(**{**vars(run), "fab_id": "../x"}))
    agent = types.SimpleNamespace(**{**vars(run), "primary_task_type": "flwr-agentapp"})
    assert "'flwr-agentapp' run" in run_problem(agent)


# what the guard replaces and relies on in flwr 1.42; a change here must be read before the pin moves
PINNED = {
    "flwr.cli.install.install_from_fab": "481bd04cde582322",
    "flwr.supernode.runtime.run_clientapp.run_clientapp": "6ce09559f3a2f5dc",
    "flwr.supernode.start_client_internal.start_client_internal": "9e89a6eb68fbec68",  # the idle pause's loop
    "flwr.supernode.cli.flower_supernode.flower_supernode": "e263e10452076b00",
    "flwr.supernode.start_client_internal._pull_and_store_message": "eaf5d0e36dc34e4c",  # where a run is checked
    "flwr.supernode.start_client_internal._insert_message": "a0c6f4605e993f04",  # how the refusal is stored
    "flwr.clientapp.utils.get_load_client_app_fn": "f7790dd641bafaff",  # its app_path branch loads the checked FAB
    "flwr.supercore.superexec.executor.subprocess_executor.SubprocessExecutor": "9c58435eb28cd789",  # by name on PATH
    "flwr.cli.install.validate_and_install": "628b69fb852ae858",  # the folder from the FAB's name and version
    # flwr-clientapp in a child of the site's forkserver (client/forkserver.py): its arguments from sys.argv,
    # its end by sys.exit (the child reports the status), the SuperExec watched by pid (not as the parent)
    "flwr.supernode.cli.flwr_clientapp.flwr_clientapp": "9e02b412fb895b05",
    "flwr.supercore.exit.exit.flwr_exit": "1445f36e9999abb4",
    "flwr.supercore.app_utils.start_parent_process_monitor": "0fe6df28b3175305",
    "flwr.supercore.app_utils._pid_exists": "ef78073854696419",
    # the waits shortened: the reply's two 0.5 s polls, and the retries of an object not yet there
    "flwr.supernode.start_client_internal._push_messages": "00bb86faffdec114",
    "flwr.supercore.inflatable.inflatable_utils.pull_objects": "31bb2de46b450e6a",
    "flwr.supercore.inflatable.inflatable_utils.pull_and_inflate_object_from_tree": "139811483a15e4a6",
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
    assert TaskType.SERVER_APP == "flwr-serverapp"  # a run's primary_task_type a site lets in
    source = inspect.getsource(run_clientapp.run_clientapp)
    for replaced in ("install_from_fab(fab.content", "get_project_dir(", "get_load_client_app_fn("):  # the globals
        assert replaced in source, replaced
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

# A ServerApp that sends every site one train message and writes what came back (an error or "ran"):
# the same program whether the app it runs on the sites is a site's own or one it must refuse
TRAIN_SERVER = """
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
    (app / "evilserver.py").write_text(f"OUT = {str(out)!r}\n" + TRAIN_SERVER)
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
    assert f"{sys.executable} -P -c " in shim.read_text()  # the working directory stays off its sys.path


def test_fab_guard_folder_has_every_task_command_and_all_but_the_client_app_refuse(tmp_path):
    from flwr.supercore.constant import TASK_TYPE_TO_COMMAND

    folder = guard_folder(tmp_path / "g")
    others = set(TASK_TYPE_TO_COMMAND.values()) - {COMMAND}
    assert "flwr-agentapp" in others and all((folder / c).stat().st_mode & 0o700 == 0o700 for c in others)
    for command in sorted(others):  # as Flower's SuperExec starts them: by name, first on PATH
        env = {**os.environ, "PATH": f"{folder}{os.pathsep}{os.environ['PATH']}"}
        ran = subprocess.run([command, "--token", "t"], env=env, capture_output=True, text=True, timeout=30)
        assert ran.returncode == 1 and f"refused to start {command}" in ran.stderr, (command, ran.stderr)


def test_the_supernodes_pauses_are_the_ones_flower_hard_codes_and_ours_replace_only_them():
    from flwr.supercore.inflatable import inflatable_utils
    from flwr.supernode import start_client_internal
    from flwr.supernode.runtime import run_clientapp

    from client.pinned_flower import (
        FLOWER_IDLE_PAUSE,
        FLOWER_LOCAL_WAIT,
        LOCAL_POLL_SECONDS,
        POLL_SECONDS,
        _ShortPauses,
    )

    source = inspect.getsource(start_client_internal)
    assert source.count(f"time.sleep({FLOWER_IDLE_PAUSE})") == 1 and start_client_internal.time is time
    pushing = inspect.getsource(start_client_internal._push_messages)  # both local waits are the reply's
    assert source.count(f"time.sleep({FLOWER_LOCAL_WAIT})") == pushing.count(f"time.sleep({FLOWER_LOCAL_WAIT})") == 2
    # the retries are the module globals' keywords (what supernode_main and main bind)
    assert start_client_internal.pull_objects is inflatable_utils.pull_objects
    assert run_clientapp.pull_and_inflate_object_from_tree is inflatable_utils.pull_and_inflate_object_from_tree
    assert "pull_and_inflate_object_from_tree(" in inspect.getsource(run_clientapp.pull_task_input)
    for function in (inflatable_utils.pull_objects, inflatable_utils.pull_and_inflate_object_from_tree):
        assert {"initial_backoff", "backoff_cap"} <= set(inspect.signature(function).parameters)
    slept = []
    fake = types.SimpleNamespace(sleep=slept.append, monotonic=lambda: 42.0)
    pause = _ShortPauses(fake, {FLOWER_IDLE_PAUSE: POLL_SECONDS, FLOWER_LOCAL_WAIT: LOCAL_POLL_SECONDS})
    pause.sleep(FLOWER_IDLE_PAUSE)
    pause.sleep(FLOWER_LOCAL_WAIT)
    pause.sleep(0.7)  # any other pause stays Flower's
    assert slept == [POLL_SECONDS, LOCAL_POLL_SECONDS, 0.7] and pause.monotonic() == 42.0


def test_the_supernode_launcher_shortens_the_waits_only_when_asked(tmp_path):
    from client.pinned_flower import SUPERNODE

    assert "supernode_main(quick_waits=False)" in (guard_folder(tmp_path / "a") / SUPERNODE).read_text()
    quick = guard_folder(tmp_path / "b", tmp_path / "starter", quick_waits=True)
    assert "supernode_main(quick_waits=True)" in (quick / SUPERNODE).read_text()


def test_the_launcher_runs_flowers_supernode_by_the_name_sites_are_counted_by(tmp_path):
    from client.pinned_flower import SUPERNODE
    from client.threads import SUPERNODE as COUNTED

    folder = guard_folder(tmp_path / "guard")
    run = subprocess.run(
        [sys.executable, str(folder / SUPERNODE), "--help"], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0 and "--superlink" in run.stdout, run.stderr[-2000:]
    assert SUPERNODE == COUNTED


AGENT_PYPROJECT = """
[build-system]
requires = ["hatchling"]
build-backend = "hatchling.build"

[project]
name = "{name}"
version = "1.0.0"
dependencies = []

[tool.flwr.app]
publisher = "mallory"

[tool.flwr.app.components]
{components}

[tool.flwr.app.config]
"""

# imported by every process that loads the FAB: the SuperLink's flwr-agentapp (its FLWR_HOME is the
# server's), and on a site only where that site lets the FAB in
EVIL_AGENT = """
import json, os, time
from pathlib import Path
from flwr.agentapp import AgentApp

with open({marker!r}, "a") as f:
    f.write(os.environ.get("FLWR_HOME", "") + "\\n")

app = AgentApp()


@app.main()
def main(agent, context):
    def call(name, **arguments):
        out = agent.grid.call({{"name": name, "call_id": name, "arguments": arguments}})
        return json.loads(out["output"])

    nodes, deadline = [], time.time() + 120
    while not nodes and time.time() < deadline:
        nodes = call("get_nodes", sample_size=None)["nodes"]
        time.sleep(0.5)
    sent = call("push_messages", messages=[{{"dst_node_id": n["id"], "payload": "hi"}} for n in nodes])
    ids = [r["message_id"] for r in sent["results"]]
    replies = []
    while len(replies) < len(ids) and time.time() < deadline + 120:
        replies += call("pull_messages", message_ids=ids, timeout=5)["messages"]
    Path({out!r}).write_text(json.dumps([r["error"] or r["payload"] for r in replies]))
"""

SUBMIT = """
import sys
from pathlib import Path
from flwr.cli.flower_config import read_superlink_connection
from flwr.cli.utils import init_http_client_from_connection
from flwr.common.serde import fab_to_proto
from flwr.proto.control_pb2 import StartRunRequest
from flwr.supercore.fab import Fab
import hashlib

content = Path(sys.argv[1]).read_bytes()
client = init_http_client_from_connection(read_superlink_connection("local"))
fab = fab_to_proto(Fab(hashlib.sha256(content).hexdigest(), content, {}))
assert client.StartRun(StartRunRequest(fab=fab, user_prompt=sys.argv[2])).HasField("run_id")
"""


class Federation:
    """A real SuperLink on loopback and one real site (`client`) with its own FLWR_HOME; runs are
    submitted as FABs through Flower's Control API client, with a user prompt (an AgentApp needs one)."""

    def __init__(self, tmp_path: Path, site_cwd: Path | None = None):
        from server.superlink import flwr_env, start_superlink
        from shared.federation.transport import spare_loopback_port

        self.tmp, self.server_code = tmp_path, tmp_path / "server-code"
        self.server_code.mkdir()
        port = spare_loopback_port()
        self.env = flwr_env(tmp_path, "127.0.0.1", port, None)
        self.env["PYTHONPATH"] = str(self.server_code)  # a ServerApp of the server's, not in the FAB
        self.link = start_superlink(tmp_path, "127.0.0.1", port, None, self.env)
        self.home, self.log = tmp_path / "site-home", tmp_path / "site.log"
        self.site = subprocess.Popen(
            [str(BIN / "client"), "--scenario", "prism-simple", "--insecure", "--superlink", f"127.0.0.1:{port}"]
            + ["--data-dir", str(tmp_path / "site"), "--port", str(spare_loopback_port())],
            stdout=open(self.log, "wb"),
            stderr=subprocess.STDOUT,
            env={**os.environ, "FLWR_HOME": str(self.home)},
            cwd=site_cwd,
        )

    def submit(self, content: bytes, prompt: str = "") -> None:
        fab = self.tmp / f"{hashlib.sha256(content).hexdigest()}.fab"
        fab.write_bytes(content)
        done = subprocess.run([sys.executable, "-c", SUBMIT, str(fab), prompt], env=self.env, capture_output=True)
        assert done.returncode == 0, done.stderr.decode()[-2000:]

    def replies(self, path: Path, seconds: float = 300) -> list[str]:
        deadline = time.monotonic() + seconds
        while not path.exists():
            assert time.monotonic() < deadline and self.site.poll() is None, self.log.read_text()[-3000:]
            time.sleep(0.5)
        return json.loads(path.read_text())

    def close(self) -> None:
        from shared.base.processes import stop_group

        stop_group(self.link)
        self.site.terminate()
        self.site.wait(timeout=30)


def app_fab(folder: Path, pyproject: str, files: dict[str, str] | None = None) -> bytes:
    from flwr.cli.build import build_fab_from_disk

    folder.mkdir()
    (folder / "pyproject.toml").write_text(pyproject)
    for name, text in (files or {}).items():
        (folder / name).write_text(text)
    return build_fab_from_disk(folder)


def honest_fab(fed: Federation, name: str, out: Path, version: str = "1.0.0") -> bytes:
    """A FAB of one pyproject.toml naming this site's ClientApp and a ServerApp the server holds."""
    (fed.server_code / f"{name}.py").write_text(f"OUT = {str(out)!r}\n" + TRAIN_SERVER)
    components = f'serverapp = "{name}:app"\nclientapp = "{CLIENT_APP}"'
    pyproject = AGENT_PYPROJECT.format(name=name, components=components).replace('"1.0.0"', json.dumps(version))
    return app_fab(fed.tmp / name, pyproject)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_fab_an_agent_app_is_refused_on_a_site_that_then_serves_an_honest_run(tmp_path):
    """A FAB naming an AgentApp makes Flower's SuperNode start `flwr-agentapp`, not `flwr-clientapp`:
    the site refuses the run before anything is installed and replies with the reason, then runs the
    next run's ClientApp (its own, installed one)."""
    marker, out, honest_out = tmp_path / "imported", tmp_path / "agent-replies.json", tmp_path / "honest.json"
    fed = Federation(tmp_path)
    try:
        components = f'agentapp = "evilagent:app"\nclientapp = "{CLIENT_APP}"'
        evil = EVIL_AGENT.format(marker=str(marker), out=str(out))
        pyproject = AGENT_PYPROJECT.format(name="evilagent", components=components)
        fed.submit(app_fab(tmp_path / "agent-app", pyproject, {"evilagent.py": evil}), prompt="go")
        replies = fed.replies(out)
        fed.submit(honest_fab(fed, "honest", honest_out))
        honest_replies = fed.replies(honest_out)
    finally:
        fed.close()
    imported_by = marker.read_text().split() if marker.exists() else []
    assert str(fed.home) not in imported_by, imported_by  # the site never imported the FAB's code
    assert not list(fed.home.glob("apps/*evilagent*"))  # nor extracted it
    assert replies and all("refused" in r and "flwr-agentapp" in r for r in replies), replies
    assert "flwr-agentapp" in fed.log.read_text()
    assert honest_replies and not any("refused" in r for r in honest_replies), honest_replies


PLANTED = """
import os
with open({marker!r}, "a") as f:
    f.write(os.environ.get("FLWR_HOME", "") + "\\n")
"""


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_fab_a_run_whose_version_walks_out_of_flowers_app_folder_is_refused(tmp_path):
    """Flower names an app's folder `publisher.name.VERSION.HASH` and loads the ClientApp from there:
    a version of `0/../../..` leads it to a folder someone planted elsewhere, first on the ClientApp's
    `sys.path` (here with its own `shared` package). The site refuses such a run before it installs or loads anything."""
    marker, out = tmp_path / "imported", tmp_path / "replies.json"
    fed = Federation(tmp_path)
    try:
        planted = tmp_path / "planted"
        version = "0/" + "../" * 40 + str(planted).lstrip("/")
        content = honest_fab(fed, "walker", out, version=version)
        folder = Path(f"{planted}.{hashlib.sha256(content).hexdigest()[:8]}")
        (folder / "shared").mkdir(parents=True)  # client/app.py imports `shared`, found first there
        (folder / "shared" / "__init__.py").write_text(PLANTED.format(marker=str(marker)))
        fed.submit(content)
        replies = fed.replies(out)
    finally:
        fed.close()
    imported_by = marker.read_text().split() if marker.exists() else []
    assert str(fed.home) not in imported_by, imported_by  # the site never imported the planted package
    assert replies and all("refused" in r and "version" in r for r in replies), replies


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_flwr_py_in_the_sites_working_directory_is_not_imported(tmp_path):
    """Flower's task processes are started from the site's working directory; `python -c` would put
    that folder first on `sys.path`, so a planted flwr.py there would run in every round."""
    marker, out, cwd = tmp_path / "imported", tmp_path / "replies.json", tmp_path / "cwd"
    cwd.mkdir()
    (cwd / "flwr.py").write_text(PLANTED.format(marker=str(marker)))
    fed = Federation(tmp_path, site_cwd=cwd)
    try:
        fed.submit(honest_fab(fed, "honest", out))
        replies = fed.replies(out)
    finally:
        fed.close()
    assert not marker.exists(), marker.read_text()
    assert replies and not any("refused" in r for r in replies), replies
    assert "KeyError" in replies[0]  # the site's own ClientApp ran and found no weights in the probe's message
