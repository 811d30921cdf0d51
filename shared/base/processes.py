"""Starting and stopping the processes a command starts: this Python on one of our modules, its child's
whole session, and the helpers Flower detaches from it (`flower-superexec --parent-pid PID`), so that
nothing outlives a run."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def python_module(module: str) -> list[str]:
    """The command that runs `module` on this Python: `-P`, so that a package of the same name in the working
    folder (a user's checkout, a download) is not imported in place of the installed code."""
    return [sys.executable, "-P", "-m", module]


def detached_helpers(pid: int) -> list[int]:
    """Flower's helpers that a process started in their own sessions (`flower-superexec --parent-pid PID`),
    and theirs in turn (the SuperExec's `flwr-serverapp --parent-pid` names the SuperExec)."""
    found: list[int] = []
    parents = {str(pid).encode()}
    while parents:
        named, parents = parents, set()
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and int(entry.name) not in found:
                try:
                    argv = (entry / "cmdline").read_bytes().split(b"\0")
                except OSError:  # the process ended while we looked
                    continue
                if b"--parent-pid" in argv and argv[argv.index(b"--parent-pid") + 1 :][:1] in ([n] for n in named):
                    found.append(int(entry.name))
                    parents.add(entry.name.encode())
    return found


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False


def stop_group(proc: subprocess.Popen, grace: float = 20.0, helpers_grace: float = 3.0) -> None:
    """Stop a process we started, everything it started in its session, and its detached helpers:
    those are not our children, so their end is watched in /proc and, past `helpers_grace`, forced
    (Flower's ServerApp process reports its end to a SuperLink that is going, and can linger)."""
    helpers = detached_helpers(proc.pid) if Path("/proc").is_dir() else []
    for pid in helpers:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:  # already gone; its helpers may not be
            proc.poll()
    deadline = time.monotonic() + helpers_grace
    while any(_running(pid) for pid in helpers) and time.monotonic() < deadline:
        time.sleep(0.05)
    for pid in helpers:
        if _running(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def listening_inodes(port: int, netns_of: int | str = "self") -> set[int]:
    """Socket inodes listening on TCP `port` (any address, IPv4 and IPv6) in the network of process
    `netns_of`, from /proc/PID/net (Linux)."""
    inodes = set()
    for table in (f"/proc/{netns_of}/net/tcp", f"/proc/{netns_of}/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                fields = line.split()
                local, state, inode = fields[1], fields[3], int(fields[9])
                if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                    inodes.add(inode)
    return inodes


def owns_listener(pid: int, port: int, netns_of: int | str = "self") -> bool | None:
    """Whether process `pid` holds the socket listening on `port` in the network of process `netns_of`
    (None: cannot tell on this system)."""
    if not Path("/proc/net/tcp").exists():
        return None
    inodes = listening_inodes(port, netns_of)
    with contextlib.suppress(OSError):
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:[") and int(target[8:-1]) in inodes:
                    return True
    return False


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it when the thread that started it dies, however it dies
    (SIGKILL, the OOM killer included)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def die_with_parent() -> None:
    """This process gets SIGTERM when its parent dies (Linux; elsewhere nothing). For a process
    someone else starts (Flower's SuperExec starts the ServerApp): if the parent is already gone,
    exit now."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    _die_with_parent()
    if os.getppid() != parent or parent == 1:
        os._exit(1)


def tied_to_parent(first: Callable[[], None] | None = None) -> dict[str, Any]:
    """Popen keywords for a child that must not outlive this process (Linux; elsewhere none), after
    `first` (e.g. shared.base.private_net.entering) ran in it. Start such children from the main thread:
    the signal follows the starting thread."""
    if not sys.platform.startswith("linux"):
        return {"preexec_fn": first} if first else {}
    if first is None:
        return {"preexec_fn": _die_with_parent}

    def both() -> None:
        first()
        _die_with_parent()

    return {"preexec_fn": both}


def exit_on_hangup() -> None:
    """SIGTERM and SIGHUP (a closed terminal or ssh session) raise SystemExit, so `finally` blocks
    stop the children this process started."""
    signal.signal(signal.SIGTERM, lambda *_: _exit_once(143))
    signal.signal(signal.SIGHUP, lambda *_: _exit_once(129))


def _exit_once(code: int) -> None:
    """Leave with `code`; a second signal while the `finally` blocks stop the children is ignored
    (it would raise inside them and leave children running: systemd and `docker stop` repeat it)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    sys.exit(code)
