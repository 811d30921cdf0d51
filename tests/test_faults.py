"""The tests' faults as a Flower mod (client/faults.py): off unless asked for, and each does what it says."""

import json
import subprocess
import sys
from collections import OrderedDict

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, Metadata, MetricRecord, RecordDict
from safetensors.numpy import load_file

from client.faults import faults_mod, parse


def _message() -> Message:
    meta = Metadata(
        run_id=1, message_id="m1", src_node_id=1, dst_node_id=5, reply_to_message_id="",
        group_id="1", created_at=0.0, ttl=3600.0, message_type="train",
    )  # fmt: skip
    config = ConfigRecord({"server-round": 2, "round-offset": 3})
    return Message(RecordDict({"config": config}), metadata=meta)


def _site(msg: Message, context: Context) -> Message:
    arrays = ArrayRecord(
        OrderedDict([("float32", Array(np.arange(4, dtype=np.float32))), ("int64", Array(np.arange(2)))])
    )
    return Message(RecordDict({"arrays": arrays, "metrics": MetricRecord({"num-examples": 9})}), reply_to=msg)


def test_the_clientapp_has_no_test_mod_unless_the_environment_asks():
    code = "from client.app import app; print(len(app._mods))"
    plain = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"PATH": ""})
    asked = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={"FEDGRASP_TEST_FAULTS": "nan"}
    )
    assert (plain.stdout.strip(), asked.stdout.strip()) == ("1", "2"), plain.stderr + asked.stderr


def test_nan_poisons_only_floating_weights_and_record_keeps_what_was_sent(tmp_path):
    context = Context(run_id=1, node_id=77, node_config={}, state=RecordDict(), run_config={})
    reply = faults_mod(parse(f"nan record={tmp_path}"))(_message(), context, _site)
    arrays = reply.content["arrays"]
    assert np.isnan(arrays["float32"].numpy()).all() and arrays["int64"].numpy().tolist() == [0, 1]
    saved = load_file(tmp_path / "round-0005-77.safetensors")  # round 2 of a run resumed after round 3
    assert np.isnan(saved["float32"]).all() and saved["int64"].tolist() == [0, 1]
    assert json.loads((tmp_path / "round-0005-77.json").read_text()) == {"round": 5, "num-examples": 9}


def test_stamps_are_ordered_wall_clock_times_and_unknown_faults_are_refused():
    context = Context(run_id=1, node_id=1, node_config={}, state=RecordDict(), run_config={})
    m = faults_mod(parse("stamps"))(_message(), context, _site).content["metrics"]
    assert m["process-started-at"] <= m["entered-at"] <= m["left-at"] and m["num-examples"] == 9
    with pytest.raises(ValueError, match="unknown explode"):
        parse("nan explode")
