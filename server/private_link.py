"""The SuperLink in a private network (shared/base/private_net.py): nginx reaches its Fleet API through a
Unix socket, the server's own Flower tools enter the network, and nobody else reaches it at all.

The socket's folder and the socket admit this user and, as root, the group of nginx's workers
(nobody's). Anything else that runs as nobody would pass those permissions too, so the relay also
checks each caller's process (`--peers-of`): only the children of the nginx master whose pid file
the proxy writes (server/proxy.py: `PID_FILE`) get through.

Where the kernel does not let this user create the network, `--isolate auto` (the default) and
`--isolate yes` refuse to start, before anything is written: a SuperLink on the host's loopback is
open to every user of the machine. `--isolate no` does not try; it is for a container without user
namespaces, whose own network already keeps other users of the host out (deploy/compose.yaml).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from server.proxy import proxy_pid_file, worker_user
from shared.base.errors import UserError
from shared.base.private_net import Unavailable, can_make_private, start_relay
from shared.base.processes import stop_group, tied_to_parent

ISOLATE_CHOICES = ("auto", "yes", "no")


@dataclass
class PrivateLink:
    """The relay that holds the SuperLink's network (`pid` is what children enter) and its socket."""

    relay: subprocess.Popen
    socket: Path

    @property
    def pid(self) -> int:
        return self.relay.pid

    def close(self) -> None:
        stop_group(self.relay, grace=5.0)
        shutil.rmtree(self.socket.parent, ignore_errors=True)


def socket_folder() -> Path:
    """A folder for the socket that only this user may enter; as root, nginx's workers (who connect
    to it) may pass through it too, by group. Under the temporary directory: a socket's path must
    fit in 108 bytes, which a run directory's may not."""
    folder = Path(tempfile.mkdtemp(prefix="fedgrasp-link-"))
    if any(c.isspace() or c in ";{}" for c in str(folder)):
        folder.rmdir()
        raise UserError(f"the temporary directory {folder.parent} has a character nginx cannot take in a socket path")
    if (workers := worker_user()) is not None:
        os.chown(folder, 0, workers[1])
        folder.chmod(0o710)
    return folder


def refusal(isolate: str, reason: str) -> UserError:
    """The one line `server` ends with where `isolate` asks for a private network that cannot be made."""
    return UserError(
        f"--isolate {isolate}: this system gives no private network ({reason}), and on the host's loopback "
        "the SuperLink's APIs are open to every user of this machine; give --isolate no to serve there anyway "
        "(e.g. in a container, whose own network keeps the host's users out)"
    )


def require_private_network(isolate: str) -> None:
    """Fail now, before the run directory is written, where `isolate` needs what this system cannot make."""
    if isolate != "no" and (reason := can_make_private()) is not None:
        raise refusal(isolate, reason)


def open_private_link(run_dir: Path, link_port: int, isolate: str) -> PrivateLink | None:
    """The relay into a fresh private network, or None with `--isolate no` (the host's loopback)."""
    if isolate == "no":
        return None
    folder = socket_folder()
    path = folder / "fleet.sock"
    try:
        relay = start_relay(
            [
                "--listen-unix",
                str(path),
                "--to-tcp",
                f"127.0.0.1:{link_port}",
                "--peers-of",
                str(proxy_pid_file(run_dir)),
            ],
            run_dir / "private-link.log",
            **tied_to_parent(),
        )
    except Unavailable as e:
        shutil.rmtree(folder, ignore_errors=True)
        raise refusal(isolate, e.strerror or str(e)) from None
    except OSError as e:
        shutil.rmtree(folder, ignore_errors=True)
        raise UserError(f"the SuperLink's private network did not start: {e.strerror or e}") from None
    if (workers := worker_user()) is not None:
        os.chown(path, 0, workers[1])
    return PrivateLink(relay, path)
