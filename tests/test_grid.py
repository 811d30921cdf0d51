"""The ServerApp's grid (server/grid.py) pulls no reply with more objects than a model update needs:
real Flower messages, deflated into their real object trees, served by a runtime client that
records what was fetched; and the Flower function it rewrites is pinned."""

from __future__ import annotations

import hashlib
import inspect
from types import SimpleNamespace

import numpy as np

from server.grid import OBJECT_SLACK, PollingGrid, objects_for


class Runtime:
    """The ServerApp's runtime API for one pull: the replies' protos and trees, their objects by id."""

    def __init__(self, replies):
        from flwr.common.serde import message_to_proto
        from flwr.proto.runtime_pb2 import PullAppMessagesResponse
        from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects, get_object_tree

        self.objects, self.fetched, self.confirmed = {}, [], []
        protos, trees = [], []
        for msg in replies:
            self.objects.update({k: v.deflate() for k, v in get_all_nested_objects(msg).items()})
            protos.append(message_to_proto(msg))
            trees.append(get_object_tree(msg))
        self.response = PullAppMessagesResponse(messages_list=protos, message_object_trees=trees)

    def PullMessages(self, request):  # noqa: N802 (Flower's name)
        return self.response

    def PullObject(self, request):  # noqa: N802
        from flwr.proto.message_pb2 import PullObjectResponse

        self.fetched.append(request.object_id)
        return PullObjectResponse(
            object_found=True, object_available=True, object_content=self.objects[request.object_id]
        )

    def ConfirmMessageReceived(self, request):  # noqa: N802
        self.confirmed.append(request.message_object_id)


def reply(node: int, arrays: dict[str, np.ndarray], to: str):
    from flwr.app import MetricRecord, RecordDict
    from flwr.app.metadata import Metadata

    from shared.federation.packing import packed_record

    content = RecordDict({"arrays": packed_record(arrays), "metrics": MetricRecord({"loss": 1.0})})
    metadata = Metadata(
        run_id=1,
        message_id="",
        src_node_id=node,
        dst_node_id=0,
        reply_to_message_id=to,
        group_id="",
        created_at=0.0,
        ttl=60,
        message_type="train",
    )
    from flwr.app.message import make_message

    msg = make_message(metadata=metadata, content=content)
    msg.metadata.__dict__["_message_id"] = msg.object_id
    return msg


def test_grid_a_reply_past_the_object_cap_is_not_fetched_and_says_why():
    from flwr.proto.node_pb2 import Node

    model = {"float32": np.zeros(1000, np.float32)}
    cap = objects_for(model)
    assert cap == 1 + 1 + OBJECT_SLACK
    honest = reply(5, model, "ins-a")
    hostile = reply(6, {f"a{k}": np.full(1, k, np.float32) for k in range(cap + 10)}, "ins-b")  # distinct: no dedup
    runtime = Runtime([honest, hostile])
    inner = SimpleNamespace(_runtime_client=runtime, _run=SimpleNamespace(run_id=1), node=Node(node_id=0))
    got = list(PollingGrid(inner, max_objects=cap).pull_messages(["ins-a", "ins-b"]))
    assert [m.metadata.reply_to_message_id for m in got] == ["ins-a", "ins-b"]
    assert not got[0].has_error() and np.array_equal(got[0].content["arrays"]["float32"].numpy(), model["float32"])
    assert got[1].has_error() and "more than the" in got[1].error.reason and got[1].metadata.src_node_id == 6
    from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects

    hostile_ids = set(get_all_nested_objects(hostile)) - set(get_all_nested_objects(honest))
    assert not hostile_ids & set(runtime.fetched)  # none of its objects was pulled
    assert runtime.confirmed == [honest.object_id, hostile.object_id]  # the SuperLink may drop both


def test_grid_rewrites_only_the_pinned_flower_pull():
    from flwr.superlink.grid.http_grid import HttpGrid

    source = inspect.getsource(HttpGrid.pull_messages)
    assert hashlib.sha256(source.encode()).hexdigest()[:16] == "67a5266a5a2ed515", (
        "flwr's pull_messages changed: reread it"
    )
