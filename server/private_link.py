"""The SuperLink in a private network (shared/base/private_net.py): nginx reaches its Fleet API through a
Unix socket, the server's own Flower tools enter the network, and nobody else reaches it at all.

Where the kernel does not let this user create the network (e.g. a container without user
namespaces: there the container's own network already keeps other users of the host out),
`--isolate auto` warns and serves the SuperLink on the host's loopback as before, `--isolate yes`
refuses to start, `--isolate no` does not try.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from server.proxy import worker_user
from shared.base.errors import UserError
from shared.base.private_net import Unavailable, start_relay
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


def open_private_link(run_dir: Path, link_port: int, isolate: str) -> PrivateLink | None:
    """The relay into a fresh private network, or None where `isolate` allows the host's loopback."""
    if isolate == "no":
        return None
    folder = socket_folder()
    path = folder / "fleet.sock"
    try:
        relay = start_relay(
            ["--listen-unix", str(path), "--to-tcp", f"127.0.0.1:{link_port}"],
            run_dir / "private-link.log",
            **tied_to_parent(),
        )
    except Unavailable as e:
        shutil.rmtree(folder, ignore_errors=True)
        if isolate == "yes":
            raise UserError(f"--isolate yes: this system gives no private network ({e.strerror})") from None
        print(
            f"server: WARNING: no private network here ({e.strerror}): the SuperLink's APIs listen on "
            f"127.0.0.1:{link_port}, where every user of this machine can reach them (see --isolate)",
            file=sys.stderr,
        )
        return None
    except OSError as e:
        shutil.rmtree(folder, ignore_errors=True)
        raise UserError(f"the SuperLink's private network did not start: {e.strerror or e}") from None
    if (workers := worker_user()) is not None:
        os.chown(path, 0, workers[1])
    return PrivateLink(relay, path)
