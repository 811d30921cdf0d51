"""The site worker (client/worker.py): rounds through it equal rounds in a fresh process, a failed
round comes back as its reason, strangers are refused, and the ClientApp stays free of torch."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client
from pathlib import Path

import numpy as np
import pytest

from client.round import RoundRequest, Site
from client.worker import KEY, SOCKET, call_worker, site_worker


def global_weights(seed: int = 0) -> dict[str, np.ndarray]:
    from shared.config.presets import get_preset
    from shared.federation.packing import Layout
    from shared.nerf.build import build_model

    model, _ = build_model(get_preset("tiny"), None, seed)
    state = model.state_dict()
    return Layout.of(state).pack(state)


def request(tmp_path: Path, packed, server_round: int, **node) -> RoundRequest:
    """A round request as the ClientApp makes it from Flower's records (keys as Flower has them)."""
    return RoundRequest.of(
        {
            "scenario": "prism-simple",
            "data-dir": str(tmp_path / "site"),
            "seed": 3,
            "threads": 1,
            "allow-preset": "tiny",
            "allow-views": "1",
            **node,
        },
        {
            "preset": "tiny",
            "rounds": 3,
            "round-offset": 0,
            "views": 1,
            "seed": 11,
            "site-index": 1,
            "server-round": server_round,
        },
        packed,
        42,
    )


def test_rounds_through_the_worker_equal_rounds_in_fresh_processes(tmp_path):
    packed = global_weights()
    with site_worker() as folder:
        first = call_worker(folder, request(tmp_path, packed, 1))
        second = call_worker(folder, request(tmp_path, first.packed, 2))  # the worker's kept model and data
    fresh_first = Site().run(request(tmp_path, packed, 1))
    fresh_second = Site().run(request(tmp_path, fresh_first.packed, 2))
    for a, b in ((first, fresh_first), (second, fresh_second)):
        assert a.packed.keys() == b.packed.keys()
        for k in a.packed:
            np.testing.assert_array_equal(a.packed[k], b.packed[k])
        assert a.metrics["loss"] == b.metrics["loss"] and a.metrics["num-examples"] == b.metrics["num-examples"]
    assert not np.array_equal(first.packed["float32"], packed["float32"])  # it trained
    assert first.metrics["threads"] == 1 and first.metrics["site-index"] == 1


def test_a_failed_round_comes_back_as_its_reason_and_the_worker_goes_on(tmp_path):
    packed = global_weights()
    wrong = {k: v[:-1] for k, v in packed.items()}
    with site_worker() as folder:
        with pytest.raises(RuntimeError, match="does not match this site's preset tiny"):
            call_worker(folder, request(tmp_path, wrong, 1))
        assert call_worker(folder, request(tmp_path, packed, 1)).metrics["steps"] > 0


def test_a_site_refuses_weights_that_are_not_finite_and_presets_or_views_it_did_not_allow(tmp_path):
    packed = global_weights()
    broken = {k: v.copy() for k, v in packed.items()}
    broken["float32"][7] = np.nan
    with pytest.raises(ValueError, match="does not allow preset 'tiny'"):
        Site().run(request(tmp_path, packed, 1, **{"allow-preset": "small"}))
    with pytest.raises(ValueError, match="does not allow 1 source views"):
        Site().run(request(tmp_path, packed, 1, **{"allow-views": "3"}))
    assert not (tmp_path / "site").exists()  # refused before rendering anything
    with pytest.raises(ValueError, match="the global model is not finite"):
        Site().run(request(tmp_path, broken, 1))


def test_only_callers_with_the_key_reach_the_worker_and_it_cleans_up(tmp_path):
    with site_worker() as folder:
        path = Path(folder)
        assert stat.S_IMODE(path.stat().st_mode) == 0o700
        assert stat.S_IMODE((path / KEY).stat().st_mode) == 0o600
        with pytest.raises(AuthenticationError):
            Client(str(path / SOCKET), family="AF_UNIX", authkey=b"not the key")
        bad = RoundRequest.of(
            {"scenario": "prism-simple", "data-dir": str(tmp_path)},
            {"preset": "huge", "rounds": 1, "round-offset": 0, "views": 1, "seed": 0},
            {},
            0,
        )
        with pytest.raises(RuntimeError, match="does not allow preset 'huge'"):  # still serving: a wrong request
            call_worker(folder, bad)
    assert not path.exists()


def test_the_clientapp_hands_the_round_to_the_worker_without_importing_torch(tmp_path):
    """A ClientApp process as Flower starts it: the app's train() on a real message, in a fresh
    interpreter; the worker (this process) trains; the child never loads torch."""
    packed = global_weights()
    np.savez(tmp_path / "global.npz", **packed)
    script = f"""
import sys, numpy as np
from collections import OrderedDict
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, Metadata, RecordDict
from client.app import train
packed = dict(np.load({str(tmp_path / "global.npz")!r}))
config = ConfigRecord({{"preset": "tiny", "rounds": 3, "round-offset": 0, "views": 1, "seed": 11,
                       "site-index": 0, "server-round": 1}})
arrays = ArrayRecord(OrderedDict((k, Array(v)) for k, v in packed.items()))
meta = Metadata(run_id=1, message_id="m1", src_node_id=1, dst_node_id=5, reply_to_message_id="",
                group_id="1", created_at=0.0, ttl=3600.0, message_type="train")
msg = Message(RecordDict({{"arrays": arrays, "config": config}}), metadata=meta)
node = {{"scenario": "prism-simple", "data-dir": {str(tmp_path / "site")!r}, "seed": 3, "threads": 1,
        "allow-preset": "tiny", "allow-views": "1", "worker": sys.argv[1]}}
ctx = Context(run_id=1, node_id=5, node_config=node, state=RecordDict(), run_config={{}})
reply = train(msg, ctx)
metrics = reply.content["metrics"]
assert metrics["worker"] == 1 and metrics["steps"] > 0, dict(metrics)
assert "torch" not in sys.modules, "the ClientApp imported torch"
print("ok", metrics["loss"])
"""
    with site_worker() as folder:
        r = subprocess.run(
            [sys.executable, "-c", script, folder], capture_output=True, text=True, timeout=300, env={**os.environ}
        )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("ok")
