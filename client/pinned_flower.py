"""Flower 1.42's site processes with this site's two changes, pinned to that version
(`tests/test_pinned_flower.py` fails when the wrapped code changes).

**The SuperNode's idle pause.** `flwr.supernode.start_client_internal`'s loop sleeps a hard-coded
3 s after every pull that brought no message, and pushes replies only after a pull: a round waits
up to 3 s to be noticed and up to 3 s more for its reply to leave (6-11 s a tiny round beyond its
training, measured by `tests/bench/bench_federation.py`). `supernode_main` runs Flower's own
`flower-supernode` with that one pause at `POLL_SECONDS`; every other sleep stays Flower's.

**A site installs no code the server sends: every FAB is checked before Flower installs it.**

Flower 1.42's SuperNode runs each task as a `flwr-clientapp` process, found by name on PATH
(`flwr.supercore.constant.TASK_TYPE_TO_COMMAND`), which pulls the run's FAB, installs it with
`flwr.cli.install.install_from_fab` and imports the ClientApp the FAB names with the FAB's folder
first on `sys.path` (flwr `supernode/runtime/run_clientapp.py`). An honest server of ours sends a
FAB of one `pyproject.toml` naming `client.app:app` (server/federated_run.py: `app_dir`), so the ClientApp
that runs is the one installed at the site. A compromised server could send its own `client/app.py`.

`client` therefore puts a folder first on the SuperNode's PATH whose `flwr-clientapp` is this
module: it replaces `install_from_fab` in Flower's run_clientapp module with `checked_install`,
which refuses (with the reason, in the site's log and the error reply) any FAB that holds more than
Flower's `.info/` files and a `pyproject.toml`, or whose `pyproject.toml` names another ClientApp,
before anything is extracted; then it runs Flower's own `flwr-clientapp`. Pinned to flwr 1.42:
`tests/test_pinned_flower.py` fails when the wrapped functions change.
"""

from __future__ import annotations

import io
import logging
import os
import shlex
import stat
import sys
import tomllib
import zipfile
from pathlib import Path

log = logging.getLogger(__name__)
CLIENT_APP = "client.app:app"  # the only ClientApp a site runs (pyproject.toml's [tool.flwr.app.components])
ALLOWED = {"pyproject.toml"}  # besides Flower's own .info/ folder
COMMAND = "flwr-clientapp"  # what Flower's SuperExec starts by name (TASK_TYPE_TO_COMMAND[CLIENT_APP])
SUPERNODE = "flower-supernode"  # the launcher's file name: client/threads.py counts sites by it
FLOWER_IDLE_PAUSE = 3  # seconds, flwr 1.42's `time.sleep(3)` after an empty pull
POLL_SECONDS = 0.25  # ours: 4 pulls a second per idle site, each a small request through the proxy


class RefusedFab(Exception):
    """The server sent a FAB this site does not run."""


def fab_problem(content: bytes) -> str | None:
    """Why this site refuses a FAB (None if it runs it): only pyproject.toml and Flower's .info/
    files, and the pyproject names this site's own ClientApp."""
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
    named = project.get("tool", {}).get("flwr", {}).get("app", {}).get("components", {}).get("clientapp")
    if named != CLIENT_APP:
        return f"its ClientApp is {str(named)[:60]!r}, not this site's {CLIENT_APP!r}"
    return None


def checked(install):
    """`install` (Flower's install_from_fab) that first refuses a FAB `fab_problem` objects to."""

    def checked_install(fab_file, *args, **kwargs):
        content = fab_file if isinstance(fab_file, bytes) else Path(fab_file).read_bytes()
        problem = fab_problem(content)
        if problem is not None:
            log.error("refused the server's FAB: %s", problem)
            print(f"client: refused the server's FAB: {problem}", file=sys.stderr, flush=True)
            raise RefusedFab(f"this site refused the server's FAB: {problem}")
        return install(fab_file, *args, **kwargs)

    return checked_install


class _ShortIdlePause:
    """Stands in for the `time` module inside Flower's SuperNode loop: its 3 s idle pause becomes
    `POLL_SECONDS`; everything else is the `time` module's."""

    def __init__(self, module):
        self._module = module

    def sleep(self, seconds: float) -> None:
        self._module.sleep(POLL_SECONDS if seconds == FLOWER_IDLE_PAUSE else seconds)

    def __getattr__(self, name: str):
        return getattr(self._module, name)


def supernode_main() -> None:
    """Flower's flower-supernode, its idle pause shortened (the launcher `guard_folder` writes runs this)."""
    import time

    from flwr.supernode import start_client_internal
    from flwr.supernode.cli.flower_supernode import flower_supernode

    start_client_internal.time = _ShortIdlePause(time)  # type: ignore[assignment]
    flower_supernode()


def guard_folder(folder: Path) -> Path:
    """A folder holding `flwr-clientapp` that runs this module (put it first on the SuperNode's PATH)."""
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    shim = folder / COMMAND
    # /bin/sh runs this Python by path: a shebang line cannot hold a path with spaces, nor a long one
    text = f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -c "from client.pinned_flower import main; main()" "$@"\n'
    tmp = folder / f".{COMMAND}.tmp"
    tmp.write_text(text)
    tmp.chmod(stat.S_IRWXU)
    os.replace(tmp, shim)
    # the SuperNode's launcher, run as `python FOLDER/flower-supernode ...` (its name is what sites are counted by)
    launcher = folder / SUPERNODE
    tmp = folder / f".{SUPERNODE}.tmp"
    tmp.write_text("from client.pinned_flower import supernode_main\n\nsupernode_main()\n")
    os.replace(tmp, launcher)
    return folder


def main() -> None:
    """Flower's flwr-clientapp, with the FAB check in place of its install_from_fab."""
    from flwr.supernode.cli.flwr_clientapp import flwr_clientapp
    from flwr.supernode.runtime import run_clientapp

    run_clientapp.install_from_fab = checked(run_clientapp.install_from_fab)
    sys.argv[0] = COMMAND  # Flower tells its processes apart by argv[0] (flwr supercore/exit/exit.py)
    flwr_clientapp()
