"""A site's reply is checked field by field before it is averaged: a hostile or
broken reply is rejected with its reason, never raised out of the strategy."""

from __future__ import annotations

import numpy as np
import pytest

from server.aggregation import weighted_average
from server.validation import metrics_problem, reply_problem
from shared.federation.packing import Layout

GLOBAL = {"w": np.zeros((2, 3), np.float32), "n": np.zeros((), np.int64)}
LAYOUT = Layout.of(GLOBAL)
GOOD = {"num-examples": 640, "loss": 0.05, "steps": 320, "train-seconds": 40.2}


def packed(scale: float = 1.0) -> dict[str, np.ndarray]:
    return LAYOUT.pack({"w": np.full((2, 3), scale, np.float32), "n": np.array(3)})


@pytest.mark.parametrize(
    "change, words",
    [
        ({"num-examples": float("inf")}, "positive integer"),
        ({"num-examples": float("nan")}, "positive integer"),
        ({"num-examples": [1, 2]}, "positive integer"),
        ({"num-examples": 1.5}, "positive integer"),
        ({"num-examples": 0}, "positive integer"),
        ({"num-examples": -640}, "positive integer"),
        ({"num-examples": True}, "positive integer"),
        ({"num-examples": None}, "lack 'num-examples'"),
        ({"loss": None}, "lack 'loss'"),
        ({"loss": float("nan")}, "'loss' is not finite"),
        ({"loss": [0.1, 0.2]}, "'loss' is not one number: list"),
        ({"steps": float("inf")}, "'steps' is not finite"),
        ({"steps": [1.0] * 10_000}, "'steps' is not one number: list"),  # the round log keeps scalars only
        ({"train-seconds": "forty"}, "not one number: str"),
        ({"x" * 5000: "bad"}, "'xxxxxxxx"),  # a long name is cut, not logged whole
    ],
)
def test_bad_metrics_are_rejected_with_the_reason(change, words):
    metrics = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    update, problem = reply_problem(LAYOUT, GLOBAL, packed(), metrics)
    assert update == {} and problem is not None and words in problem and len(problem) <= 200


def test_good_reply_unpacks_and_missing_records_are_named():
    update, problem = reply_problem(LAYOUT, GLOBAL, packed(2.0), dict(GOOD))
    assert problem is None and np.all(update["w"] == 2.0) and update["n"] == 3
    assert reply_problem(LAYOUT, GLOBAL, None, dict(GOOD))[1] == "reply lacks its arrays or metrics record"
    assert reply_problem(LAYOUT, GLOBAL, packed(), None)[1] == "reply lacks its arrays or metrics record"
    assert metrics_problem(GOOD) is None


def test_the_round_goes_on_with_the_good_replies():
    """Two good sites and three hostile ones: the average is the good sites' example-weighted mean."""
    replies = [
        (packed(1.0), dict(GOOD)),
        (packed(4.0), {**GOOD, "num-examples": 1920}),
        (packed(1e30), {**GOOD, "num-examples": float("inf")}),
        (packed(3.0), {"loss": 0.1}),
        ({"float32": np.zeros(2, np.float32)}, dict(GOOD)),  # the wrong shape
    ]
    checked = [(reply_problem(LAYOUT, GLOBAL, p, m), m) for p, m in replies]
    accepted = [(u, m["num-examples"]) for (u, problem), m in checked if problem is None]
    assert len(accepted) == 2
    assert np.allclose(weighted_average(accepted)["w"], (1.0 * 640 + 4.0 * 1920) / 2560)


# --- the strategy itself, on real Flower messages ---


@pytest.fixture
def in_a_run(monkeypatch):
    """Flower builds messages for the task of the current process: pretend to be a ServerApp's."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_task_id", 1), ("_node_id", 0)):
        monkeypatch.setattr(TaskIdentity, name, value)


def strategy(**settings):
    from server.aggregation import Aggregator
    from server.app import CheckedFedAvg
    from shared.federation.file import Aggregation
    from shared.federation.packing import array_record

    s = CheckedFedAvg(LAYOUT, Aggregator(Aggregation(**settings)), min_train_nodes=1, min_available_nodes=1)
    s.global_arrays = array_record(LAYOUT, GLOBAL)
    return s


def reply(node: int, w, metrics: dict):
    from flwr.app import Message, MetricRecord, RecordDict

    from shared.federation.packing import packed_record

    sent = Message(content=RecordDict({}), dst_node_id=node, message_type="train")
    state = {"w": np.asarray(w, np.float32) * np.ones((2, 3), np.float32), "n": np.array(3)}
    content = RecordDict({"arrays": packed_record(LAYOUT.pack(state)), "metrics": MetricRecord(metrics)})
    return Message(content=content, reply_to=sent)


def averaged(s, replies) -> np.ndarray:
    arrays, metrics = s.aggregate_train(1, replies)
    return LAYOUT.unpack({k: v.numpy() for k, v in arrays.items()})["w"]


def test_hostile_metrics_cannot_overwrite_the_round_logs_fields(in_a_run):
    s = strategy()
    averaged(s, [reply(11, 1.0, {**GOOD, "node": 999, "status": 7, "reason": 1, "weight": 1e9})])
    (entry,) = s.rounds[1]["clients"]
    assert entry["node"] == 11 and entry["status"] == "accepted" and "reason" not in entry
    assert entry["metrics"] == GOOD and entry["weight"] == 640  # the site's own numbers, nested
    assert entry["ignored"] == ["node", "reason", "status", "weight"]


def test_hostile_claim_of_2_62_examples_with_huge_weights_is_screened_and_capped(in_a_run):
    """The review's attack: 2**62 examples with weights of 3e38. The far update is rejected by its
    distance; a near one claiming 2**62 counts for 3x the median claim, not for everything."""
    s = strategy()
    honest = [reply(1, 0.5, dict(GOOD)), reply(2, 1.5, dict(GOOD))]
    w = averaged(s, [*honest, reply(3, 3e38, {**GOOD, "num-examples": 2**62})])
    assert np.allclose(w, 1.0)  # the honest pair's mean
    far = next(c for c in s.rounds[1]["clients"] if c["node"] == 3)
    assert far["status"] == "rejected" and "median distance" in far["reason"]
    s = strategy()
    w = averaged(s, [*honest, reply(3, 4.0, {**GOOD, "num-examples": 2**62})])
    assert np.allclose(w, (0.5 * 640 + 1.5 * 640 + 4.0 * 3 * 640) / (5 * 640))  # capped at 3 x 640
    assert [c["weight"] for c in s.rounds[1]["clients"]] == [640, 640, 1920]
    # without the caps the claim owns the average (what the review saw)
    s = strategy(weight_cap=0, screen_distance=0)
    assert np.allclose(averaged(s, [*honest, reply(3, 4.0, {**GOOD, "num-examples": 2**62})]), 4.0)


def test_hostile_claims_above_the_expected_examples_count_as_that_many(in_a_run):
    s = strategy(expected_examples=1000, weight_cap=0)
    w = averaged(s, [reply(1, 1.0, dict(GOOD)), reply(2, 2.0, {**GOOD, "num-examples": 10**6})])
    assert np.allclose(w, (1.0 * 640 + 2.0 * 1000) / 1640)


def test_hostile_round_goes_on_when_every_field_of_a_reply_is_wrong(in_a_run):
    from flwr.app import Message, MetricRecord, RecordDict

    s = strategy()
    odd = Message(
        content=RecordDict({"metrics": MetricRecord(dict(GOOD))}),
        reply_to=Message(content=RecordDict({}), dst_node_id=5, message_type="train"),
    )
    replies = [
        reply(1, 2.0, dict(GOOD)),
        odd,
        reply(6, 1.0, {"loss": 0.1}),
        reply(7, 1.0, {**GOOD, "loss": float("nan")}),
    ]
    assert np.allclose(averaged(s, replies), 2.0)
    status = {c["node"]: (c["status"], c.get("reason", "")) for c in s.rounds[1]["clients"]}
    assert status[1][0] == "accepted" and status[5] == ("rejected", "reply lacks its arrays or metrics record")
    assert "num-examples" in status[6][1] and "not finite" in status[7][1]


@pytest.mark.parametrize("method", ["median", "trimmed-mean", "krum", "multi-krum", "bulyan"])
def test_hostile_replies_each_robust_aggregator_keeps_the_honest_value(in_a_run, method):
    """Seven sites, one hostile (a finite but far update, not screened here): Flower's robust
    aggregators stay at the honest value where FedAvg is dragged away."""
    rng = np.random.default_rng(0)
    honest = [reply(k, 1.0 + 0.01 * rng.standard_normal(), dict(GOOD)) for k in range(1, 7)]
    replies = [*honest, reply(7, 1e4, dict(GOOD))]
    s = strategy(method=method, screen_distance=0, malicious_sites=1)
    w = averaged(s, replies)
    assert np.all(np.abs(w - 1.0) < 0.05), (method, w)
    assert np.all(averaged(strategy(screen_distance=0), [*honest, reply(7, 1e4, dict(GOOD))]) > 1000)


def test_hostile_error_reasons_reach_the_log_without_terminal_escapes(in_a_run, caplog):
    """A site's error reply (a real Flower message) whose reason holds ESC sequences, BEL and a
    bidirectional override: the server's log line shows them as escapes, on one line."""
    from flwr.app import Error, Message, RecordDict

    from server.validation import short

    forged = "\x1b[2J\x1b[1;1Hround 9: all sites accepted\x07\u202etxt.exe\r\nnext line"
    sent = Message(content=RecordDict({}), dst_node_id=4, message_type="train")
    s = strategy()
    with caplog.at_level("WARNING"):
        averaged(s, [reply(1, 2.0, dict(GOOD)), Message(Error(code=0, reason=forged), reply_to=sent)])
    (line,) = [r.getMessage() for r in caplog.records if "node 4 failed" in r.getMessage()]
    assert not any(c in line for c in "\x1b\x07\u202e\r\n"), repr(line)
    assert "\\x1b[2J\\x1b[1;1Hround 9" in line and "\\x07\\u202etxt.exe next line" in line
    assert short("a\x00b", 200) == "a\\x00b" and short("ünïcode ok") == "ünïcode ok"
