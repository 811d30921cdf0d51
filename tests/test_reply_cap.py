"""A site's reply larger than a model update is refused by the SuperLink before anything of it is
stored (server/pinned_superlink.py): a real `server` (SuperLink, nginx, ServerApp) and a site that
speaks Flower's own Fleet client (flwr.supernode.fleet_http_connection), replying to its train
instruction first with ten times the allowed objects, then with ten times the allowed bytes."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from shared.federation.transport import spare_loopback_port

BIN = Path(sys.executable).parent


def stored(db: Path, ids: set[str]) -> tuple[int, int]:
    """(objects of `ids` in the SuperLink's database, bytes of those with content)."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30) as con:
        rows = con.execute("SELECT object_id, length(content) FROM objects").fetchall()
    mine = [(i, n or 0) for i, n in rows if i in ids]
    return len(mine), sum(n for _, n in mine)


def reply_to(instruction, arrays: dict[str, np.ndarray]):
    """A train reply carrying `arrays`, its id set as Flower's SuperNode sets it: (message, tree, objects)."""
    from flwr.app import Array, ArrayRecord, Message, MetricRecord, RecordDict
    from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects, get_object_tree

    content = RecordDict(
        {"arrays": ArrayRecord({k: Array(v) for k, v in arrays.items()}), "metrics": MetricRecord({"num-examples": 1})}
    )
    message = Message(content, reply_to=instruction)
    message.metadata.__dict__["_message_id"] = message.object_id
    return message, get_object_tree(message), get_all_nested_objects(message)


def push(connection, instruction, arrays: dict[str, np.ndarray]) -> tuple[list[int | str], set[str]]:
    """Send the reply as Flower's SuperNode does (the message, then each object asked for, in the
    tree's order): the errors met on the way (HTTP statuses), and the ids of the reply's objects."""
    from flwr.supercore.inflatable.inflatable_object import iterate_object_tree
    from flwr.supercore.run import RunNotRunningException  # a BaseException: the run ended meanwhile

    _, _, send, _, _, _, push_object, _ = connection
    message, tree, objects = reply_to(instruction, arrays)
    errors: list[int | str] = []
    try:
        wanted, session = send(message, tree, 0.0)
    except httpx.HTTPStatusError as e:
        return [e.response.status_code], set(objects)
    for node in iterate_object_tree(tree):
        if node.object_id not in wanted:
            continue
        try:
            push_object(message.metadata.run_id, session, node.object_id, objects[node.object_id].deflate())
        except httpx.HTTPStatusError as e:
            errors.append(e.response.status_code)
        except (Exception, RunNotRunningException) as e:  # Flower's own complaint, kept for the assertion
            errors.append(type(e).__name__)
    return errors, set(objects)


def instruction_for(connection, timeout: float = 300):
    """The first message the ServerApp sends this site."""
    receive = connection[1]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = receive()
        if got is not None:
            return got[0]
        time.sleep(0.5)
    raise AssertionError("no instruction reached the site")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_reply_ten_times_the_cap_is_refused_before_it_is_stored(tmp_path):
    from flwr.supernode.fleet_http_connection import http_request_response

    from server.federated_run import reply_limits
    from shared.federation.settings import RunSettings

    limits = reply_limits(RunSettings(preset="tiny"))
    fed, port = tmp_path / "one.toml", spare_loopback_port()
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 1\nmin_clients = 1\nround_timeout = 600\neval_every = 0\n')
    run = tmp_path / "run"
    argv = [str(BIN / "server"), "--federation", str(fed), "--run-dir", str(run), "--port", str(port)]
    server = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not (run / "flwr-app").exists():  # the proxy is checked and the run is being submitted
            assert server.poll() is None and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.5)
        seen = {}  # asserted after the connection: Flower's context manager logs and swallows exceptions
        with http_request_response(f"127.0.0.1:{port}", insecure=True, max_retries=3) as connection:
            instruction = instruction_for(connection)
            # ten times the objects: each array is itself and one chunk
            many = {f"a{i}": np.full(4, i, np.float32) for i in range(5 * limits.objects)}
            seen["many"] = push(connection, instruction, many)
            seen["many stored"] = stored(run / "superlink.db", seen["many"][1])
            # ten times the bytes, in few objects (5 MiB chunks)
            rng = np.random.default_rng(0)
            chunks = -(-10 * limits.nbytes // (5 * 2**20))
            big = {f"b{i}": rng.standard_normal(5 * 2**20 // 4).astype(np.float32) for i in range(chunks)}
            seen["big"] = push(connection, instruction, big)
            seen["big stored"] = stored(run / "superlink.db", seen["big"][1])
        errors, ids = seen["many"]
        assert len(ids) >= 10 * limits.objects
        assert errors == [413] and seen["many stored"] == (0, 0)
        errors, ids = seen["big"]
        assert errors and set(errors) == {413}
        assert seen["big stored"][1] <= limits.nbytes
        assert "refused unstored" in (run / "superlink.log").read_text()
    finally:
        server.terminate()
        server.wait(timeout=60)
