"""The tests' faults (client/faults.py): off unless the environment asks, and each does what it says."""

import json
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file

from client.faults import faulty_reply, parse


def _packed():
    return {"float32": np.arange(4, dtype=np.float32), "int64": np.arange(2)}


def test_the_clientapp_has_no_fault_unless_the_environment_asks():
    code = "import client.app as a; print(len(a.app._mods), sorted(a.FAULTS))"
    runs = [
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        for env in ({"PATH": ""}, {"FEDGRASP_TEST_FAULTS": "nan"}, {"FEDGRASP_TEST_FAULTS": "hang stamps"})
    ]
    shown = [r.stdout.strip() for r in runs]
    # SecAgg+'s, the update codec's and the privacy mod always (client/app.py); the hang mod when asked
    assert shown == ["3 []", "3 ['nan']", "4 ['hang', 'stamps']"], [r.stderr[-500:] for r in runs]


def test_nan_poisons_only_floating_weights_and_record_keeps_what_was_sent(tmp_path):
    packed, metrics = faulty_reply(parse(f"nan record={tmp_path}"), 5, 77, _packed(), {"num-examples": 9}, 0.0)
    assert np.isnan(packed["float32"]).all() and packed["int64"].tolist() == [0, 1] and metrics == {"num-examples": 9}
    saved = load_file(tmp_path / "round-0005-77.safetensors")
    assert np.isnan(saved["float32"]).all() and saved["int64"].tolist() == [0, 1]
    assert json.loads((tmp_path / "round-0005-77.json").read_text()) == {"round": 5, "num-examples": 9}


def test_no_fault_is_the_reply_itself_stamps_are_ordered_and_unknown_faults_are_refused():
    packed = _packed()
    same, metrics = faulty_reply({}, 1, 1, packed, {"num-examples": 3}, 0.0)
    assert same is packed and metrics == {"num-examples": 3}
    import time

    entered = time.time()
    _, m = faulty_reply(parse("stamps"), 1, 1, packed, {"num-examples": 3}, entered)
    assert m["process-started-at"] <= m["entered-at"] == entered <= m["left-at"] and m["num-examples"] == 3
    with pytest.raises(ValueError, match="unknown explode"):
        parse("nan explode")
