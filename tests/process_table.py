"""What the tests see of running processes (Linux /proc): a server's children, liveness, a free port."""

from __future__ import annotations

import socket
from pathlib import Path


def cmdlines() -> dict[int, tuple[int, bytes]]:
    """pid -> (parent pid, command line) of every process."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ")
            ppid = int((proc / "stat").read_text().split(")")[-1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(proc.name)] = (ppid, cmdline)
    return out


def servers_children(run_dir: Path) -> dict[int, bytes]:
    """The SuperLink and nginx of the run in `run_dir` (their command lines name it) and their children
    (nginx's worker, Flower's SuperExec)."""
    table = cmdlines()
    found = {
        pid: cmd
        for pid, (_, cmd) in table.items()
        if str(run_dir).encode() in cmd and (b"flower-superlink" in cmd or b"nginx" in cmd)
    }
    grew = True
    while grew:
        kids = {pid: cmd for pid, (ppid, cmd) in table.items() if ppid in found and pid not in found}
        found.update(kids)
        grew = bool(kids)
    return found


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


def descendants(pid: int) -> dict[int, bytes]:
    """Every process below `pid` (children, theirs, ...), with its command line."""
    table = cmdlines()
    found: dict[int, bytes] = {}
    frontier = {pid}
    while frontier:
        kids = {p: cmd for p, (ppid, cmd) in table.items() if ppid in frontier and p not in found}
        found.update(kids)
        frontier = set(kids)
    return found
