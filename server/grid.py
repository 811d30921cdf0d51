"""A Grid that looks for the sites' replies often, and pulls no reply larger than a model update.

Flower 1.42's `send_and_receive` (flwr/superlink/grid/http_grid.py) sleeps a fixed 3 s between
pulls, so every round ended up to 3 s after its last reply arrived (measured at tiny: 2.1-4.1 s
from the last site's reply to the ServerApp seeing it). This Grid hands everything to Flower's
own and replaces that loop, with the same semantics (replies until all are in or the timeout
passes) and a short pause between pulls: one small request to the local SuperLink.

Flower's `pull_messages` fetches and inflates every object of a reply before anything can look at
it, and a registered site chooses how many objects its reply has. With `max_objects` set, this
Grid's `pull_messages` counts a reply's object tree first: one with more objects than a model
update needs is not fetched; the SuperLink is told it was received (so it drops its objects) and
the round sees an error reply that says why. Only that function is rewritten (`_pull_capped`),
against flwr 1.42's runtime API; `tests/test_grid.py` fails when Flower's own changes.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable
from typing import Any, cast

from flwr.app import Message, RecordDict
from flwr.proto.node_pb2 import NodeInfo  # the type Grid.get_nodes yields
from flwr.serverapp import Grid
from flwr.supercore.run import Run

log = logging.getLogger(__name__)
PULL_INTERVAL = 0.1  # seconds between pulls of the replies
CHUNK = 5 * 2**20  # flwr 1.42's largest array chunk (FLWR_PRIVATE_MAX_ARRAY_CHUNK_SIZE)
OBJECT_SLACK = 32  # the message, its record dict, records, arrays: a handful; 32 leaves room
OBJECT_OVERHEAD = 4096  # bytes per object beyond its array data: a header, a small protobuf, child ids
BYTES_SLACK = 2**20  # the metrics and configs of a reply: kilobytes; 1 MiB leaves room


def objects_for(arrays: dict[str, Any]) -> int:
    """Objects a reply carrying `arrays` (name -> numpy array) needs: their chunks, plus slack."""
    return objects_for_sizes([a.nbytes for a in arrays.values()])


def objects_for_sizes(sizes: Iterable[int]) -> int:
    """Objects a reply carrying arrays of these byte sizes needs: each array's chunks and itself, plus slack."""
    return sum(max(1, math.ceil(n / CHUNK)) + 1 for n in sizes) + OBJECT_SLACK


def bytes_for_sizes(sizes: Iterable[int]) -> int:
    """Bytes the objects of a reply carrying arrays of these sizes hold at most (server/pinned_superlink.py)."""
    sizes = list(sizes)
    return sum(sizes) + objects_for_sizes(sizes) * OBJECT_OVERHEAD + BYTES_SLACK


class PollingGrid(Grid):
    def __init__(self, grid: Grid, interval: float = PULL_INTERVAL, max_objects: int | None = None):
        self.grid, self.interval, self.max_objects = grid, interval, max_objects

    def set_run(self, run: Run) -> None:
        self.grid.set_run(run)

    @property
    def run(self) -> Run:
        return self.grid.run

    def create_message(
        self, content: RecordDict, message_type: str, dst_node_id: int, group_id: str, ttl: float | None = None
    ) -> Message:
        return self.grid.create_message(content, message_type, dst_node_id, group_id, ttl)

    def get_node_ids(self) -> Iterable[int]:
        return self.grid.get_node_ids()

    def get_nodes(self) -> Iterable[NodeInfo]:
        return self.grid.get_nodes()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        return self.grid.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        if self.max_objects is None or not hasattr(self.grid, "_runtime_client"):
            return self.grid.pull_messages(message_ids)
        return _pull_capped(self.grid, message_ids, self.max_objects)

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> Iterable[Message]:
        waiting = set(self.push_messages(messages))
        deadline = None if timeout is None else time.monotonic() + timeout
        replies: list[Message] = []
        while waiting:
            got = list(self.pull_messages(waiting))
            replies += got
            waiting -= {m.metadata.reply_to_message_id for m in got}
            if not waiting or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(self.interval)
        return replies


def _pull_capped(grid: Any, message_ids: Iterable[str], max_objects: int) -> list[Message]:
    """flwr 1.42 HttpGrid.pull_messages with the object count checked before any object is fetched."""
    import httpx

    client, run_id = grid._runtime_client, grid._run.run_id
    try:
        return _pull(grid, client, run_id, list(message_ids), max_objects)
    except httpx.HTTPStatusError as e:  # as Flower's: a pull too large for the runtime API is retried later
        if e.response.status_code == httpx.codes.REQUEST_ENTITY_TOO_LARGE:
            log.error("pulling the replies was refused as too large; trying again at the next pull")
            return []
        raise


def _pull(grid: Any, client: Any, run_id: int, message_ids: list[str], max_objects: int) -> list[Message]:
    from flwr.app.error import Error
    from flwr.app.message import make_message
    from flwr.app.metadata import Metadata
    from flwr.common.constant import ErrorCode
    from flwr.proto.message_pb2 import ConfirmMessageReceivedRequest
    from flwr.proto.runtime_pb2 import PullAppMessagesRequest
    from flwr.supercore.constant import SYSTEM_MESSAGE_TYPE
    from flwr.supercore.date import now
    from flwr.supercore.inflatable.inflatable_object import iterate_object_tree
    from flwr.supercore.inflatable.inflatable_protobuf_utils import make_pull_object_fn_protobuf
    from flwr.supercore.inflatable.inflatable_utils import ObjectPullError, inflate_object_from_contents, pull_objects

    res = client.PullMessages(PullAppMessagesRequest(message_ids=message_ids))
    out: list[Message] = []
    for proto, tree in zip(res.messages_list, res.message_object_trees, strict=True):
        msg_id = proto.metadata.message_id
        ids = [t.object_id for t in iterate_object_tree(tree)]
        reason = None
        if len(ids) > max_objects:
            reason = f"the reply has {len(ids)} objects, more than the {max_objects} a model update needs"
            log.warning("refused a reply from node %s unread: %s", proto.metadata.src_node_id, reason)
        else:
            fetch = make_pull_object_fn_protobuf(pull_object_protobuf=client.PullObject, node=grid.node, run_id=run_id)
            try:
                # a reply's message is visible before its objects have all arrived: ask again after 0.1 s, at
                # most 0.5 s apart, as the sites do (client/pinned_flower.py), not after Flower's 1 s, doubling
                contents = pull_objects(object_ids=ids, pull_object_fn=fetch, initial_backoff=0.1, backoff_cap=0.5)
            except ObjectPullError as e:
                reason = f"the reply's objects are unavailable: {e}"
        client.ConfirmMessageReceived(
            ConfirmMessageReceivedRequest(node=grid.node, run_id=run_id, message_object_id=msg_id)
        )
        if reason is not None:
            metadata = Metadata(
                run_id=run_id,
                message_id="",
                src_node_id=proto.metadata.src_node_id,
                dst_node_id=grid.node.node_id,
                message_type=SYSTEM_MESSAGE_TYPE,
                group_id="",
                ttl=0,
                reply_to_message_id=proto.metadata.reply_to_message_id,
                created_at=now().timestamp(),
            )
            out.append(make_message(metadata=metadata, error=Error(code=ErrorCode.MESSAGE_UNAVAILABLE, reason=reason)))
            continue
        message = cast(Message, inflate_object_from_contents(msg_id, contents))
        message.metadata.__dict__["_message_id"] = msg_id
        out.append(message)
    return out
