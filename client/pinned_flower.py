"""Flower 1.42's site processes with this site's changes, pinned to that version
(`tests/test_pinned_flower.py` fails when the wrapped code changes).

**The SuperNode's pauses.** `flwr.supernode.start_client_internal`'s loop sleeps a hard-coded
3 s after every pull that brought no message, and pushes replies only after a pull: a round waits
up to 3 s to be noticed and up to 3 s more for its reply to leave (6-11 s a tiny round beyond its
training, measured by `tests/bench/bench_federation.py`). `supernode_main` runs Flower's own
`flower-supernode` with that pause at `POLL_SECONDS`. With `quick_waits` (what `client` runs) two
more of Flower's waits are shortened: its 0.5 s polls of its own state for the ClientApp's reply
and that reply's objects (`_push_messages`, no request leaves the machine) become
`LOCAL_POLL_SECONDS`, and an object of the server's message that the server has not finished
pushing (the SuperNode sees the message before its objects; Flower's `pull_objects` waits 1 s, then
doubles up to 10 s) is looked for again as `PULL_BACKOFF` says. The same holds for `flwr-clientapp`,
which Flower starts before the SuperNode has all of the message (`LOCAL_PULL_BACKOFF`): a cold
process spent that time importing flwr.

**flwr-clientapp starts warm.** Each message's `flwr-clientapp` is a new process that imports
flwr (1.8-2.5 s on a busy 2-core machine). With a forkserver folder (`guard_folder`'s `starter`,
client/forkserver.py), the `flwr-clientapp` on the SuperNode's PATH hands its arguments, streams
and environment to the site's forkserver, which has imported `CLIENTAPP_IMPORTS` once and forks a
child that runs `main` below: one fresh process per message as before, with every check below.

**A site runs nothing but its own installed ClientApp.** Flower 1.42's SuperNode installs and
imports whatever FAB the server names: for each message of a run it has not seen it fetches the run
and its FAB, and its SuperExec starts the run's task by name from PATH, `flwr-agentapp` for a run
whose FAB names an AgentApp and `flwr-clientapp` otherwise (`start_client_internal.py`,
`flwr.supercore.constant.TASK_TYPE_TO_COMMAND`); that process installs the FAB with
`install_from_fab` into `$FLWR_HOME/apps/PUBLISHER.NAME.VERSION.HASH` and imports the app from there
with that folder first on `sys.path`, finding the folder again from the run's name and version
(`supernode/runtime/run_clientapp.py`). An honest server of ours sends a FAB of one `pyproject.toml`
naming `client.app:app` (server/federated_run.py: `app_dir`). So this module, for `client`:

- in the SuperNode (`supernode_main`), checks a new run before Flower fetches, stores or starts
  anything for it: a run that is not a ServerApp's (whose task would not be `flwr-clientapp`), whose
  name or version is not a plain name (a version of `0/../..` walks Flower's folder out of
  `$FLWR_HOME/apps`), whose FAB does not hash to the run's hash, or whose FAB `fab_problem` objects
  to, is answered with an error reply naming the reason (in the site's log too), and the SuperNode
  goes on; a run it lets in reaches Flower as the very run and FAB that were checked;
- puts a folder first on the SuperNode's PATH (`guard_folder`) holding a program for every command
  of `TASK_TYPE_TO_COMMAND`: `flwr-clientapp` is `main` below, each other one refuses with its
  reason and exits 1, should a task of another type ever be started;
- in `flwr-clientapp` (`main`), checks the FAB again before Flower installs it, installs it into a
  fresh folder of this process and loads the ClientApp from that folder, the one the checked bytes
  (their hash) were extracted into, not one looked up by the run's name and version.
"""

from __future__ import annotations

import functools
import hashlib
import io
import logging
import os
import re
import shlex
import shutil
import stat
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
MAIN = "client.pinned_flower:main"  # flwr-clientapp's function, cold or in the forkserver's child
CLIENT_APP = "client.app:app"  # the only ClientApp a site runs (pyproject.toml's [tool.flwr.app.components])
ALLOWED = {"pyproject.toml"}  # besides Flower's own .info/ folder
COMMAND = "flwr-clientapp"  # what Flower's SuperExec starts by name (TASK_TYPE_TO_COMMAND[CLIENT_APP])
SERVER_APP_RUN = "flwr-serverapp"  # TaskType.SERVER_APP: the runs of a ServerApp, whose site tasks are COMMAND
SUPERNODE = "flower-supernode"  # the launcher's file name: client/threads.py counts sites by it
FLOWER_IDLE_PAUSE = 3  # seconds, flwr 1.42's `time.sleep(3)` after an empty pull
POLL_SECONDS = 0.25  # ours: 4 pulls a second per idle site, each a small request through the proxy
FLOWER_LOCAL_WAIT = 0.5  # seconds, flwr 1.42's two `time.sleep(0.5)` in `_push_messages`
LOCAL_POLL_SECONDS = 0.05  # ours: a look at the SuperNode's own state, in this process
# Retries of an object not there yet. Flower's: after 1 s, doubling up to 10 s (tries at 0, 1, 3, 7 s: an object
# pushed at 1.5 s was fetched at 3 s). Ours: from the server, each retry one small request through the proxy;
# from the SuperNode, in flwr-clientapp, a request on this machine
PULL_BACKOFF = (0.1, 0.5)  # seconds: the first retry, the longest pause between two
LOCAL_PULL_BACKOFF = (0.05, 0.2)
# Imported once by the site's forkserver: Flower's flwr-clientapp and what the ClientApp (client/app.py,
# client/secure.py for SecAgg+, client/faults.py's recording) imports; client.app itself is imported by
# each child, under its own environment (tests/test_warm_clientapp.py checks that this list covers it)
CLIENTAPP_IMPORTS = (
    "flwr.supernode.cli.flwr_clientapp",
    "flwr.supernode.runtime.run_clientapp",
    "flwr.cli.install",
    "flwr.clientapp.utils",
    "flwr.app",
    "flwr.clientapp",
    "flwr.client.mod",
    "flwr.common.secure_aggregation.secaggplus_constants",
    "flwr.compat.common.recorddict_compat",
    "safetensors.numpy",
    "shared.federation.packing",
    "shared.federation.settings",
    "client.faults",
    "client.privacy",
    "client.round",
    "client.secure",
    "client.update_codec",
    "client.worker",
    "client.pinned_flower",
)
# a publisher, name or version that is one plain path component (Flower joins them into a folder name)
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+!-]{0,99}")


class RefusedFab(Exception):
    """The server sent a FAB this site does not run."""


def name_problem(what: str, value: object) -> str | None:
    """Why `value` cannot be part of Flower's app folder name (None if it can)."""
    if isinstance(value, str) and PLAIN_NAME.fullmatch(value) and ".." not in value:
        return None
    return f"its {what} {str(value)[:60]!r} is not a plain name (letters, digits, . _ + ! -, no '..')"


def fab_problem(content: bytes, fab_id: str | None = None, fab_version: str | None = None) -> str | None:
    """Why this site refuses a FAB (None if it runs it): only pyproject.toml and Flower's .info/
    files, the pyproject names this site's own ClientApp, its publisher, name and version are plain
    names, and (when given) the run's `fab_id` and `fab_version` are the FAB's own."""
    try:
        with zipfile.ZipFile(io.BytesIO(content)) as z:
            names = z.namelist()
            extra = sorted(n for n in names if n not in ALLOWED and not n.startswith(".info/"))
            if extra:
                shown = ", ".join(repr(n[:60]) for n in extra[:3])
                return f"it holds files besides pyproject.toml ({len(extra)}: {shown})"
            if "pyproject.toml" not in names:
                return "it has no pyproject.toml"
            project = tomllib.loads(z.read("pyproject.toml").decode())
    except (zipfile.BadZipFile, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError) as e:
        return f"it is not a readable FAB ({type(e).__name__})"
    app = project.get("tool", {}).get("flwr", {}).get("app", {})
    named = app.get("components", {}).get("clientapp")
    if named != CLIENT_APP:
        return f"its ClientApp is {str(named)[:60]!r}, not this site's {CLIENT_APP!r}"
    parts = (app.get("publisher"), project.get("project", {}).get("name"), project.get("project", {}).get("version"))
    for what, value in zip(("publisher", "name", "version"), parts, strict=True):
        if problem := name_problem(what, value):
            return problem
    if fab_id is not None and (fab_id, fab_version) != (f"{parts[0]}/{parts[1]}", parts[2]):
        return f"its run names another app ({fab_id[:60]!r} {str(fab_version)[:60]!r}) than its pyproject.toml"
    return None


def run_problem(run) -> str | None:
    """Why this site refuses a run (Flower's `Run`) before it fetches the FAB (None if it goes on)."""
    if run.primary_task_type != SERVER_APP_RUN:
        kind = str(run.primary_task_type)[:40]
        return f"its run is a {kind!r} run: this site runs only a ServerApp's runs, with its own ClientApp ({COMMAND})"
    publisher, _, name = str(run.fab_id).partition("/")
    for what, value in (("publisher", publisher), ("name", name), ("version", run.fab_version)):
        if problem := name_problem(what, value):
            return problem
    return None


def refuse(problem: str) -> str:
    """Say in the site's log why the server's FAB is refused; the reason the server is told."""
    log.error("refused the server's FAB: %s", problem)
    print(f"client: refused the server's FAB: {problem}", file=sys.stderr, flush=True)
    return f"this site refused the server's FAB: {problem}"


def checked_run(state, receive, get_run, get_fab) -> tuple:
    """Stand-ins for the SuperNode's `receive`, `get_run` and `get_fab` (its connection's calls), and
    a list: a message of a run not in `state` is held back while the run and its FAB are checked; a
    refused one goes into the list as (message, reason), and for an admitted one Flower's later
    `get_run` and `get_fab` return the run and FAB that were checked, not a second answer of the server's."""
    runs: dict[int, Any] = {}
    fabs: dict[str, Any] = {}
    refused: list[tuple[Any, str]] = []

    def receive_checked():
        got = receive()
        if got is None or state.get_run(got[0].metadata.run_id) is not None:
            return got  # nothing, or a run this SuperNode already let in
        run = get_run(got[0].metadata.run_id)
        problem = run_problem(run)
        if problem is None:
            fab = get_fab(run.fab_hash, run.run_id)
            if hashlib.sha256(fab.content).hexdigest() != run.fab_hash:
                problem = "its FAB does not hash to the run's FAB hash"
            else:
                problem = fab_problem(fab.content, run.fab_id, run.fab_version)
        if problem is not None:
            refused.append((got[0], problem))
            return None
        runs[run.run_id], fabs[run.fab_hash] = run, fab
        return got

    # Flower calls these only for the run of the message receive_checked has just let through
    return receive_checked, runs.__getitem__, lambda fab_hash, run_id: fabs[fab_hash], refused


def refusing(pull):
    """`pull` (Flower's `_pull_and_store_message`, keyword arguments) that answers a message of a run
    `checked_run` refuses with an error reply, the way Flower answers a FAB that fails verification
    (an error reply, nothing stored for the run, the SuperNode goes on)."""
    from flwr.app import Error, Message
    from flwr.common.constant import ErrorCode
    from flwr.supernode import start_client_internal

    def pull_checked(**kwargs):
        state, store = kwargs["state"], kwargs["object_store"]
        receive, get_run, get_fab, refused = checked_run(state, kwargs["receive"], kwargs["get_run"], kwargs["get_fab"])
        run_id = pull(**{**kwargs, "receive": receive, "get_run": get_run, "get_fab": get_fab})
        if not refused:
            return run_id
        message, problem = refused[0]
        reply = Message(Error(ErrorCode.INVALID_FAB, refuse(problem)), reply_to=message)
        start_client_internal._insert_message(reply, state, store)
        return message.metadata.run_id

    return pull_checked


def checked(install, folder: Path, installed: dict[str, Path]):
    """`install` (Flower's install_from_fab) that first refuses a FAB `fab_problem` objects to, then
    extracts it into `folder` (fresh, this process's) and records where, by the FAB's hash."""

    def checked_install(fab_file, *args, **kwargs):
        content = fab_file if isinstance(fab_file, bytes) else Path(fab_file).read_bytes()
        problem = fab_problem(content)
        if problem is not None:
            raise RefusedFab(refuse(problem))
        path = install(content, install_dir=folder, skip_prompt=True)
        installed[hashlib.sha256(content).hexdigest()] = Path(path)
        return path

    return checked_install


def installed_folder(installed: dict[str, Path], fab_hash: str) -> Path:
    """The folder the checked FAB of this hash was extracted into (ValueError for any other)."""
    if fab_hash not in installed:
        raise ValueError(f"FAB {fab_hash[:16]!r} is not the one this site checked and installed")
    return installed[fab_hash]


def bound_loader(get_load_client_app_fn, installed: dict[str, Path]):
    """Flower's `get_load_client_app_fn` whose ClientApp comes from the folder the checked FAB (by its
    hash) was extracted into. Flower's own `app_path` branch then checks that the run's name and
    version are that folder's pyproject's and loads the ClientApp that pyproject names."""

    def get_bound_loader(default_app_ref: str, app_path: str | None, multi_app: bool):
        def load(fab_id: str, fab_version: str, fab_hash: str):
            folder = str(installed_folder(installed, fab_hash))
            return get_load_client_app_fn(default_app_ref="", app_path=folder, multi_app=True)(
                fab_id, fab_version, fab_hash
            )

        return load

    return get_bound_loader


class _ShortPauses:
    """Stands in for the `time` module inside Flower's SuperNode loop: a sleep of a length in
    `pauses` is that entry's shorter one; everything else is the `time` module's."""

    def __init__(self, module, pauses: dict[float, float]):
        self._module, self._pauses = module, pauses

    def sleep(self, seconds: float) -> None:
        self._module.sleep(self._pauses.get(seconds, seconds))

    def __getattr__(self, name: str):
        return getattr(self._module, name)


def supernode_main(quick_waits: bool = False) -> None:
    """Flower's flower-supernode, its idle pause shortened (and with `quick_waits` its waits for
    its own ClientApp's reply and its first retry of an object not yet there) and each new run
    checked (the launcher `guard_folder` writes runs this)."""
    import time

    from flwr.supernode import start_client_internal
    from flwr.supernode.cli.flower_supernode import flower_supernode

    pauses = {FLOWER_IDLE_PAUSE: POLL_SECONDS, **({FLOWER_LOCAL_WAIT: LOCAL_POLL_SECONDS} if quick_waits else {})}
    start_client_internal.time = _ShortPauses(time, pauses)  # type: ignore[assignment]
    if quick_waits:
        first, cap = PULL_BACKOFF
        pull = functools.partial(start_client_internal.pull_objects, initial_backoff=first, backoff_cap=cap)
        start_client_internal.pull_objects = pull
    start_client_internal._pull_and_store_message = refusing(start_client_internal._pull_and_store_message)
    flower_supernode()


def refusal_script(command: str) -> str:
    """/bin/sh for a task command this site does not run: the reason on stderr (the site's log), exit 1."""
    reason = f"client: refused to start {command}: this site runs only its own ClientApp ({COMMAND})"
    return f"#!/bin/sh\necho {shlex.quote(reason)} >&2\nexit 1\n"


def write_program(folder: Path, name: str, text: str, mode: int) -> None:
    tmp = folder / f".{name}.tmp"
    tmp.write_text(text)
    tmp.chmod(mode)
    os.replace(tmp, folder / name)


def guard_folder(folder: Path, starter: Path | None = None, quick_waits: bool = False) -> Path:
    """A folder holding a program for every task command of Flower's SuperExec (`flwr-clientapp`
    runs `main`, through the forkserver in `starter` if given; the others refuse) and the
    SuperNode's launcher (`quick_waits`: see `supernode_main`); put it first on the SuperNode's PATH."""
    from flwr.supercore.constant import TASK_TYPE_TO_COMMAND

    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    # /bin/sh runs this Python by path: a shebang line cannot hold a path with spaces, nor a long one;
    # -P: the working directory is not put first on sys.path (a flwr.py there would be imported)
    python = f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -P -c"
    clientapp = f'{python} "from client.pinned_flower import main; main()" "$@"\n'
    if starter is not None:  # client/forkserver.py's launcher: main in a forked child, or here if it cannot
        code = f"from client.forkserver import launch; launch({MAIN!r}, {COMMAND!r})"
        clientapp = f'{python} "{code}" {shlex.quote(str(starter))} "$@"\n'
    for command in sorted(set(TASK_TYPE_TO_COMMAND.values()) | {COMMAND}):
        write_program(folder, command, clientapp if command == COMMAND else refusal_script(command), stat.S_IRWXU)
    # the SuperNode's launcher, run as `python FOLDER/flower-supernode ...` (its name is what sites are
    # counted by); a script's own folder, this private one, is what Python puts first on its sys.path
    launcher = f"from client.pinned_flower import supernode_main\n\nsupernode_main(quick_waits={quick_waits})\n"
    write_program(folder, SUPERNODE, launcher, 0o600)
    return folder


def main() -> None:
    """Flower's flwr-clientapp, with the FAB check in place of its install_from_fab, the ClientApp
    loaded from where the checked FAB was extracted, and the message's objects looked for again
    as `LOCAL_PULL_BACKOFF` says."""
    from flwr.supernode.cli.flwr_clientapp import flwr_clientapp
    from flwr.supernode.runtime import run_clientapp

    folder = Path(tempfile.mkdtemp(prefix="fedgrasp-app-"))
    installed: dict[str, Path] = {}
    run_clientapp.install_from_fab = checked(run_clientapp.install_from_fab, folder, installed)
    # the app's folder for runtime dependencies (off on sites) and for loading: the checked one
    run_clientapp.get_project_dir = lambda fab_id, fab_version, fab_hash: installed_folder(installed, fab_hash)
    run_clientapp.get_load_client_app_fn = bound_loader(run_clientapp.get_load_client_app_fn, installed)
    first, cap = LOCAL_PULL_BACKOFF
    inflate = run_clientapp.pull_and_inflate_object_from_tree
    run_clientapp.pull_and_inflate_object_from_tree = functools.partial(inflate, initial_backoff=first, backoff_cap=cap)
    sys.argv[0] = COMMAND  # Flower tells its processes apart by argv[0] (flwr supercore/exit/exit.py)
    try:
        flwr_clientapp()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
