"""The site's SuperNode in a private network (shared/base/private_net.py), so that its ClientAppIo port,
which hands a ClientApp the global model and takes its update with no account check, is reachable
by this site's own Flower processes only.

The SuperNode still has to reach the server. Its one way out is an HTTP proxy (Flower's HTTP
client honours HTTP(S)_PROXY): inside, a relay on 127.0.0.1:PROXY_PORT passes each connection
through a Unix socket in a 0700 folder to a relay outside, which opens it to the server's address
and to nothing else. TLS stays end to end: a `CONNECT` tunnel carries it, and the SuperNode checks
the server's certificate against the name it dials as before.

As on the server, where the system has no user namespaces `--isolate auto` (the default) and
`yes` refuse in one line: on the host's loopback the Runtime API would be open to every user of
the machine, so running there is a choice made on purpose, `--isolate no` (which does not try). A
site that must itself go through a proxy of its own to reach the server runs with `--isolate no`.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from shared.base.errors import UserError
from shared.base.private_net import Unavailable, start_relay
from shared.base.processes import stop_group, tied_to_parent

ISOLATE_CHOICES = ("auto", "yes", "no")
PROXY_PORT = 3128  # inside the private network, where no other listener exists


@dataclass
class PrivateNode:
    """The relays around the SuperNode's network: `inside` holds it (children enter its pid)."""

    inside: subprocess.Popen
    outside: subprocess.Popen
    folder: Path

    def environment(self, env: dict[str, str], runtime_port: int) -> dict[str, str]:
        """`env` with the proxy for the way out; the SuperNode's own Runtime API stays direct."""
        proxy = f"http://127.0.0.1:{PROXY_PORT}"
        direct = f"http://127.0.0.1:{runtime_port},http://localhost:{runtime_port}"
        names = ("http_proxy", "https_proxy", "all_proxy", "no_proxy")
        kept = {k: v for k, v in env.items() if k.lower() not in names}
        values = {"http_proxy": proxy, "https_proxy": proxy, "no_proxy": direct}
        return {**kept, **values, **{k.upper(): v for k, v in values.items()}}

    def close(self) -> None:
        for relay in (self.inside, self.outside):
            stop_group(relay, grace=5.0)
        shutil.rmtree(self.folder, ignore_errors=True)


def open_private_node(superlink: str, isolate: str) -> PrivateNode | None:
    """The SuperNode's private network with its one way out, to `superlink` (HOST:PORT); None where
    `isolate` allows running without it."""
    if isolate == "no":
        return None
    folder = Path(tempfile.mkdtemp(prefix="fedgrasp-node-"))
    way_out, log = folder / "out.sock", folder / "relay.log"
    outside = inside = None
    try:
        outside = start_relay(
            ["--outside", "--listen-unix", str(way_out), "--to-tcp", superlink, "--connect-only", superlink],
            log,
            **tied_to_parent(),
        )
        inside = start_relay(
            ["--listen-tcp", f"127.0.0.1:{PROXY_PORT}", "--to-unix", str(way_out)], log, **tied_to_parent()
        )
        return PrivateNode(inside, outside, folder)
    except Unavailable as e:
        raise UserError(
            f"--isolate {isolate}: this system gives no private network ({e.strerror}), and on the host's "
            "loopback this SuperNode's Runtime API is open to every user of this machine; give --isolate no "
            "to run there anyway (e.g. in a container, whose own network keeps the host's users out)"
        ) from None
    except OSError as e:
        raise UserError(f"the SuperNode's private network did not start: {e.strerror or e}") from None
    finally:
        if inside is None:
            if outside is not None:
                stop_group(outside, grace=5.0)
            shutil.rmtree(folder, ignore_errors=True)
    return None
