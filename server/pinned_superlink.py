"""Flower 1.42's SuperLink with this server's one change, pinned to that version
(`tests/test_pinned_superlink.py` fails when the wrapped code changes).

**A site's reply is refused before any of its objects is stored when it is larger than a model
update.** Flower's Fleet API stores a reply and preregisters its whole object tree at push-messages
(flwr `superlink/servicer/fleet/fleet_handlers.py`: `push_messages` calls
`state.store_message_and_object_tree`), then stores every object the site pushes into the
SuperLink's database (`push_object` calls `state.store_object`). The ServerApp's grid counts a
reply's objects only when it pulls the reply (server/grid.py), by which time a registered site has
stored as many objects as it chose. Here `push_messages` counts the reply's object tree first and
refuses a reply of more than `OBJECTS_ENV` objects with HTTP 413, storing nothing; and `push_object`
refuses, unstored, an object that would take its reply's bytes past `BYTES_ENV`, and any object of
a push session this wrapper did not see open. The SuperNode logs the refusal and goes on; the round
treats the site as one that did not answer. `server` sets both limits from the model it serves
(server/federated_run.py: `reply_cap`) and starts this module through `launcher`.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

OBJECTS_ENV = "FEDGRASP_REPLY_OBJECTS"  # the most objects a site's reply may have
BYTES_ENV = "FEDGRASP_REPLY_BYTES"  # the most bytes a site's reply's objects may hold together
SUPERLINK = "flower-superlink"  # the launcher's file name: the tests and process checks find the SuperLink by it
OPEN_SESSIONS = 4096  # push sessions remembered: a site opens one per reply, so a few per round


class ReplyCap:
    """The limits and the bytes stored so far in each open push session (Flower's handlers run in
    FastAPI's thread pool: one lock)."""

    def __init__(self, objects: int, nbytes: int) -> None:
        self.objects, self.nbytes = objects, nbytes
        self.stored: OrderedDict[str, int] = OrderedDict()
        self.lock = threading.Lock()

    def opened(self, session_id: str) -> None:
        with self.lock:
            self.stored[session_id] = 0
            while len(self.stored) > OPEN_SESSIONS:
                self.stored.popitem(last=False)

    def take(self, session_id: str, size: int) -> str | None:
        """Count `size` more bytes against the session: None, or why they are refused."""
        with self.lock:
            if session_id not in self.stored:
                return "its push session was not opened by a reply this SuperLink accepted"
            if self.stored[session_id] + size > self.nbytes:
                return f"its reply's objects would hold more than the {self.nbytes} bytes a model update needs"
            self.stored[session_id] += size
            return None


def refuse(reason: str) -> Exception:
    """The 413 the site gets, written to the SuperLink's log through Flower's logger (its console)."""
    from fastapi import HTTPException
    from flwr.common.logger import log as flower_log

    flower_log(logging.WARNING, "refused unstored: %s", reason)
    return HTTPException(status_code=413, detail=reason)


def capped_push_messages(push_messages: Callable, cap: ReplyCap) -> Callable:
    """Flower's push-messages handler that first counts the reply's object tree."""
    from flwr.supercore.inflatable.inflatable_object import iterate_object_tree

    def push(request: Any, state: Any) -> Any:
        for tree in request.message_object_trees[:1]:  # Flower's handler stores the first alone
            count = sum(1 for _ in iterate_object_tree(tree))
            if count > cap.objects:
                node = request.node.node_id
                raise refuse(f"a reply from node {node} has {count} objects, more than the {cap.objects} allowed")
        response = push_messages(request=request, state=state)
        cap.opened(response.session_id)
        return response

    return push


def capped_push_object(push_object: Callable, cap: ReplyCap) -> Callable:
    """Flower's push-object handler that stores no object past its reply's byte budget."""

    def push(request: Any, state: Any) -> Any:
        problem = cap.take(request.session_id, len(request.object_content))
        if problem is not None:
            raise refuse(f"an object from node {request.node.node_id}: {problem}")
        return push_object(request=request, state=state)

    return push


def install(cap: ReplyCap) -> None:
    """Put the capped handlers where Flower's Fleet routes look them up (module attributes, read at call time)."""
    from flwr.superlink.servicer.fleet import fleet_handlers

    fleet_handlers.push_messages = capped_push_messages(fleet_handlers.push_messages, cap)
    fleet_handlers.push_object = capped_push_object(fleet_handlers.push_object, cap)


def superlink_main() -> None:
    """Flower's flower-superlink with the reply cap from the environment (the launcher runs this);
    with neither variable set, Flower's own handlers (a SuperLink driven without a model, in tests)."""
    from flwr.superlink.cli import flower_superlink

    if OBJECTS_ENV in os.environ or BYTES_ENV in os.environ:
        try:
            install(ReplyCap(int(os.environ[OBJECTS_ENV]), int(os.environ[BYTES_ENV])))
        except (KeyError, ValueError):
            print(f"{SUPERLINK}: {OBJECTS_ENV} and {BYTES_ENV} must both be whole numbers", file=sys.stderr)
            sys.exit(2)
    flower_superlink()


def launcher(folder: Path) -> list[str]:
    """The command that starts this SuperLink: this Python on a launcher file named `SUPERLINK`
    in `folder` (its own folder first on sys.path, not the working directory)."""
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    path, tmp = folder / SUPERLINK, folder / f".{SUPERLINK}.tmp"
    tmp.write_text("from server.pinned_superlink import superlink_main\n\nsuperlink_main()\n")
    os.replace(tmp, path)
    return [sys.executable, str(path)]
