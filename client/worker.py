"""The site worker: `client` runs its site's rounds in its own process, so a round costs training.

Flower 1.42 starts a fresh ClientApp process for every message (`flwr-clientapp` takes a one-use
token). Training there means importing torch, opening the site's data and building the model
every round (measured at tiny: 3.1-3.8 s from process start to the app, 1.3-1.5 s of set-up, for
0.3 s of training steps). So `client` keeps a worker thread that holds torch, the model and the
site's data for the whole federation, and the ClientApp only hands it the round (client/app.py).

The worker is a thread of `client`: it lives and dies with it. It listens on a Unix socket in a
directory only this user can enter (`tempfile.mkdtemp`, mode 0700) and checks each caller with a
random key kept in a file there (mode 0600), so only this user's processes reach it; the
directory is removed when `client` stops.
"""

from __future__ import annotations

import contextlib
import secrets
import shutil
import sys
import tempfile
import threading
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Connection, Listener
from pathlib import Path

from client.round import RoundReply, RoundRequest, Site

SOCKET, KEY = "socket", "key"


@contextmanager
def site_worker(site: Site | None = None) -> Iterator[str]:
    """A worker thread serving rounds while the block runs; yields its directory (node config `worker`)."""
    folder = Path(tempfile.mkdtemp(prefix="fedgrasp-site-"))
    try:
        key = secrets.token_bytes(32)
        (folder / KEY).touch(mode=0o600)
        (folder / KEY).write_bytes(key)
        listener = Listener(str(folder / SOCKET), family="AF_UNIX", authkey=key)
        closing = threading.Event()
        worker = threading.Thread(
            target=serve, args=(listener, site or Site(), closing), daemon=True, name="fedgrasp-site-worker"
        )
        worker.start()
        try:
            yield str(folder)
        finally:
            closing.set()
            listener.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def serve(listener: Listener, site: Site, closing: threading.Event) -> None:
    """Answer round requests one at a time until the listener closes."""
    import shared.nerf.site_round  # noqa: F401  (torch and the model code, once, before the first round)

    while not closing.is_set():
        try:
            conn = listener.accept()
        except AuthenticationError:
            continue  # not a caller that holds the key
        except OSError:
            return  # closed
        with conn:
            answer(conn, site)


def answer(conn: Connection, site: Site) -> None:
    try:
        request = conn.recv()
    except (EOFError, OSError):
        return
    try:
        reply: tuple[str, object] = ("ok", site.run(request))
    except Exception as err:  # the ClientApp turns it into Flower's error reply; the trace stays here
        traceback.print_exc(file=sys.stderr)
        reply = ("error", f"{type(err).__name__}: {err}")
    with contextlib.suppress(OSError):  # the ClientApp is gone (the round timed out)
        conn.send(reply)


def call_worker(folder: str, request: RoundRequest) -> RoundReply:
    """Run `request` on the site worker in `folder`; raises RuntimeError with the worker's reason."""
    key = (Path(folder) / KEY).read_bytes()
    with Client(str(Path(folder) / SOCKET), family="AF_UNIX", authkey=key) as conn:
        conn.send(request)
        status, value = conn.recv()
    if status != "ok":
        raise RuntimeError(f"the site's round failed: {value}")
    assert isinstance(value, RoundReply)
    return value
