"""A warm start for a command that its parent starts afresh for every task: Python's forkserver idea.

Flower 1.42's SuperExec starts `flwr-clientapp` by name for every message, a new interpreter that
imports flwr before the ClientApp does anything: 1.8-2.5 s of every round at tiny and small on a
busy 2-core machine (`python -X importtime`; the ClientApp's log stamps, `FLWR_LOG_LEVEL=DEBUG`),
for 0.4-0.8 s of tiny training. `client` keeps one forkserver process per site that has imported
those modules once. The command on the SuperNode's PATH (`launch`, a small interpreter without
them) hands the forkserver its arguments, environment, working directory, umask and standard
streams; the forkserver forks a child that runs the command's one function (fixed when the
forkserver starts, never chosen by a caller) with them, and the launcher waits for the child's
exit status and leaves with it, passing on the signals it gets. So each task still runs in a
process of its own that starts clean of any other task's state, started by the SuperExec's call,
writing where that call's streams go.

Who may ask: as for the site worker (client/worker.py), a Unix socket in a folder only this user
can enter (mode 0700) and a random key in a file there (0600). The child runs in the forkserver's
user and network namespaces, so a caller from other ones is refused: the SuperNode runs in a
private network (client/private_node.py), and the loopback address of its Runtime API means
another listener in any other network. A refused or unreachable forkserver leaves the launcher
to run the command itself, cold.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Connection, Listener
from multiprocessing.reduction import recvfds, sendfds
from pathlib import Path
from typing import Any, NoReturn

SOCKET, KEY = "socket", "key"
STREAMS = 3  # stdin, stdout, stderr
FORWARDED = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)  # what the launcher passes on to the child
SERVE = "from client.forkserver import serve; serve()"


class Unavailable(Exception):
    """The forkserver did not start the command (gone, not ready, or it refused the caller)."""


@contextmanager
def forkserver(target: str, preload: Sequence[str], env: dict[str, str], **popen: Any) -> Iterator[Path]:
    """A forkserver for `target` ("module:function") that has imported `preload`, while the block
    runs; yields its folder (what `launch` is given). `popen`: how it is started (e.g. entering
    the SuperNode's network, client/cli.py)."""
    folder = Path(tempfile.mkdtemp(prefix="fedgrasp-warm-"))
    proc = None
    try:
        (folder / KEY).touch(mode=0o600)
        (folder / KEY).write_bytes(secrets.token_bytes(32))
        # -P: as the cold launcher (client/pinned_flower.py), no working directory on sys.path
        argv = [sys.executable, "-P", "-c", SERVE, str(folder), target, *preload]
        proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, **popen)
        yield folder
    finally:
        if proc is not None:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        shutil.rmtree(folder, ignore_errors=True)


def resolve(target: str) -> Callable[[], object]:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def namespaces() -> list[str]:
    """This process's user and network namespaces ([] where /proc does not show them)."""
    try:
        return [os.readlink(f"/proc/self/ns/{kind}") for kind in ("user", "net")]
    except OSError:
        return []


def reap(*_: object) -> None:
    """SIGCHLD: collect the ended children (nobody else waits for them)."""
    with contextlib.suppress(ChildProcessError):
        while os.waitpid(-1, os.WNOHANG)[0]:
            pass


def serve() -> None:
    """The forkserver process: `python -P -c SERVE FOLDER TARGET [MODULE ...]`. It listens first,
    so a launcher that comes while the modules load waits for them instead of starting cold."""
    folder, target, preload = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
    listener = Listener(str(folder / SOCKET), family="AF_UNIX", backlog=16, authkey=(folder / KEY).read_bytes())
    began = time.perf_counter()
    for name in preload:
        importlib.import_module(name)
    function, own = resolve(target), namespaces()
    seconds = time.perf_counter() - began
    print(
        f"client: forkserver ready for {target} ({len(sys.modules)} modules, {seconds:.1f} s)",
        file=sys.stderr,
        flush=True,
    )
    signal.signal(signal.SIGCHLD, reap)
    while True:
        try:
            conn = listener.accept()
        except (AuthenticationError, EOFError, ConnectionError):
            continue  # not a caller that holds the key, or one that went away during the handshake
        except OSError:
            return  # closed
        code = start(conn, listener, function, own)
        if code is not None:  # in the child, its command done: leave as a process of its own would
            raise SystemExit(code)


def start(conn: Connection, listener: Listener, function: Callable[[], object], own: list[str]) -> int | None:
    """Fork a child for the caller on `conn`. In the forkserver: None, the caller's streams closed
    here. In the child: the command's exit status, after it ran with the caller's state."""
    with conn:
        try:
            request = conn.recv()
            with socket.socket(fileno=os.dup(conn.fileno())) as sock:
                streams = recvfds(sock, STREAMS)
        except (EOFError, OSError, RuntimeError):
            return None  # the caller went away
        if not isinstance(request, dict) or request.get("namespaces") != own:
            with contextlib.suppress(OSError):
                conn.send(
                    ("refused", "its caller runs in another network namespace than the forkserver (or sent no request)")
                )
        else:
            sys.stdout.flush()
            sys.stderr.flush()  # nothing of the forkserver's own buffered output ends up in the child's
            if os.fork() == 0:
                listener.close()  # the child's copy; the socket file stays (multiprocessing unlinks in its creator only)
                return child(conn, request, streams, function)
        for fd in streams:
            os.close(fd)
    return None


def child(conn: Connection, request: dict, streams: list[int], function: Callable[[], object]) -> int:
    """Become the caller's process (its streams, folder, umask, environment, arguments), run
    `function`, tell the caller how it ended; its exit status."""
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # the command's own subprocesses are waited for as usual
    for number, fd in enumerate(streams):
        os.dup2(fd, number)  # sys.stdin/out/err and loggers bound to them now use the caller's streams
    for fd in streams:
        os.close(fd)
    os.chdir(request["cwd"])
    os.umask(request["umask"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.argv = list(request["argv"])
    if "numpy" in sys.modules:  # its global generator was seeded once, in the forkserver (random reseeds itself)
        sys.modules["numpy"].random.seed()
    with contextlib.suppress(OSError):
        conn.send(("started", os.getpid()))
    code = run(function)
    sys.stdout.flush()
    sys.stderr.flush()
    with contextlib.suppress(OSError):
        conn.send(("exited", code))
    return code


def run(function: Callable[[], object]) -> int:
    """`function`'s exit status, as the interpreter would give it for a script that called it."""
    try:
        function()
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(e.code, file=sys.stderr)
        return 1
    except BaseException:
        traceback.print_exc()
        return 1
    return 0


def launch(cold: str, name: str = "flwr-clientapp") -> NoReturn:
    """The command `name` on PATH: `python -P -c "...launch(COLD, NAME)" FOLDER ARGS...`. Started by
    the forkserver in FOLDER with ARGS, or, where that is unavailable, `cold` ("module:function") run here."""
    folder, args = Path(sys.argv[1]), sys.argv[2:]
    try:
        sys.exit(started(folder, [sys.argv[0], *args], name))
    except Unavailable as e:
        print(f"client: {name} starts cold ({e})", file=sys.stderr, flush=True)
    sys.argv = [sys.argv[0], *args]
    sys.exit(run(resolve(cold)))


def started(folder: Path, argv: list[str], name: str) -> int:
    """Have the forkserver in `folder` run the command with `argv` and this process's state; its
    exit status. Unavailable if it never started it."""
    try:
        key = (folder / KEY).read_bytes()
        conn = Client(str(folder / SOCKET), family="AF_UNIX", authkey=key)
    except (OSError, EOFError, AuthenticationError) as e:
        raise Unavailable(f"no forkserver in {folder}: {type(e).__name__}") from None
    with conn:
        umask = os.umask(0)
        os.umask(umask)
        request = {"argv": argv, "env": dict(os.environ), "cwd": os.getcwd(), "umask": umask}
        # a signal that comes before the child's pid is known waits, then goes to the child
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, FORWARDED)
        try:
            conn.send({**request, "namespaces": namespaces()})
            with socket.socket(fileno=os.dup(conn.fileno())) as sock:
                sendfds(sock, list(range(STREAMS)))
            status, value = conn.recv()
            if status != "started":
                raise Unavailable(f"the forkserver refused: {value}")
            for number in FORWARDED:
                signal.signal(number, lambda number, _frame: os.kill(value, number))
        except (OSError, EOFError) as e:
            raise Unavailable(f"the forkserver went away: {type(e).__name__}") from None
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        try:
            return int(conn.recv()[1])
        except (OSError, EOFError):
            print(f"client: {name} (pid {value}) ended without an exit status", file=sys.stderr)
            return 1
