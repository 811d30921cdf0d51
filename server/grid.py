"""A Grid that looks for the sites' replies often: Flower's waits 3 s between looks.

Flower 1.42's `send_and_receive` (flwr/superlink/grid/http_grid.py) sleeps a fixed 3 s between
pulls, so every round ended up to 3 s after its last reply arrived (measured at tiny: 2.1-4.1 s
from the last site's reply to the ServerApp seeing it). This Grid hands everything to Flower's
own and only replaces that loop, with the same semantics (replies until all are in or the
timeout passes) and a short pause between pulls: one small request to the local SuperLink.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from flwr.app import Message, RecordDict
from flwr.proto.node_pb2 import NodeInfo  # the type Grid.get_nodes yields
from flwr.serverapp import Grid
from flwr.supercore.run import Run

PULL_INTERVAL = 0.1  # seconds between pulls of the replies


class PollingGrid(Grid):
    def __init__(self, grid: Grid, interval: float = PULL_INTERVAL):
        self.grid, self.interval = grid, interval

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
        return self.grid.pull_messages(message_ids)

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
