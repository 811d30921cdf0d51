"""A site's reply is checked field by field before it is averaged (issue 17, item 2): a hostile or
broken reply is rejected with its reason, never raised out of the strategy."""

from __future__ import annotations

import numpy as np
import pytest

from server.validation import metrics_problem, reply_problem, weighted_average
from shared.weights import Layout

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
        ({"loss": [0.1, 0.2]}, "loss must be one number"),
        ({"steps": float("inf")}, "'steps' is not finite"),
        ({"train-seconds": "forty"}, "not a number"),
    ],
)
def test_bad_metrics_are_rejected_with_the_reason(change, words):
    metrics = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    update, problem = reply_problem(LAYOUT, GLOBAL, packed(), metrics)
    assert update == {} and problem is not None and words in problem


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
