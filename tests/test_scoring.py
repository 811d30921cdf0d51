"""Episode scoring on scripted attempt sequences, counted by hand."""

from __future__ import annotations

import math

import pytest

from shared.evaluation.scoring import (
    Attempt,
    EpisodeScore,
    aggregate,
    mean_over_scenarios,
    score_episode,
)

F = Attempt(False)


def L(i: int) -> Attempt:
    return Attempt(True, i)


def test_all_lifted_first_try_stops_when_the_scene_is_empty():
    s = score_episode([L(2), L(0), L(1)], objects=3)
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn, s.attempts, s.attempts_vgn) == (3, 3, 3, 3, 3)
    assert s.rate("strict_success") == s.rate("lifted_with_recovery") == s.rate("percent_cleared") == 1.0


def test_failures_then_recovery():
    # 4 objects: F L F F L L F L -> strict counts attempts 1-4 (1 lift); recovery attempts 1-8 (4 lifts).
    outcomes = [F, L(0), F, F, L(3), L(1), F, L(2)]
    s = score_episode(outcomes, objects=4)
    assert s.lifted_strict == 1 and s.rate("strict_success") == 0.25
    assert s.lifted_with_recovery == 4 and s.rate("lifted_with_recovery") == 1.0
    # VGN stops after the two failures in a row at attempts 3 and 4: one object removed.
    assert s.cleared_vgn == 1 and s.attempts_vgn == 4 and s.rate("percent_cleared") == 0.25


def test_alternating_failures_never_trigger_vgn_stop():
    s = score_episode([F, L(0), F, L(1), F, L(2)], objects=3)
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn, s.attempts_vgn) == (1, 3, 3, 6)


def test_two_failures_at_the_start_end_vgn_episode_at_once():
    s = score_episode([F, F, L(0), L(1)], objects=2)
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn, s.attempts_vgn) == (0, 2, 0, 2)


def test_nothing_lifted_in_all_attempts():
    s = score_episode([F] * 4, objects=2)
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn) == (0, 0, 0)


def test_short_recordings_count_what_is_there():
    s = score_episode([L(0)], objects=3)
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn, s.attempts) == (1, 1, 1, 1)


def test_lift_without_object_index_counts():
    s = score_episode([Attempt(True), F, Attempt(True)], objects=2)
    assert (s.lifted_strict, s.lifted_with_recovery) == (1, 2)


@pytest.mark.parametrize(
    ("outcomes", "objects", "words"),
    [
        ([F] * 5, 2, "at most 4"),
        ([L(0), L(1), F], 2, "after the scene was empty"),
        ([L(0), F, L(0)], 2, "already lifted"),
        ([L(5)], 2, "outside"),
        ([], 0, "at least one object"),
    ],
)
def test_inconsistent_recordings_are_rejected(outcomes, objects, words):
    with pytest.raises(ValueError, match=words):
        score_episode(outcomes, objects)


def test_aggregate_pools_scenes_then_averages_repeats():
    # Repeat 1: scene A (2 objects) strict 1, recovery 2; scene B (3 objects) strict 3.
    r1 = [score_episode([L(0), F, L(1)], 2), score_episode([L(0), L(1), L(2)], 3)]
    # Repeat 2: scene A nothing (VGN stops at 2 failures), scene B 1 strict, 2 with recovery.
    r2 = [score_episode([F, F, F, F], 2), score_episode([F, L(1), F, F, L(0), F], 3)]
    out = aggregate([r1, r2])
    strict = [4 / 5, 1 / 5]
    recovery = [5 / 5, 2 / 5]
    cleared = [5 / 5, 1 / 5]  # r2 scene B: F L F F -> stop after one removal
    for metric, per_repeat in (
        ("strict_success", strict),
        ("lifted_with_recovery", recovery),
        ("percent_cleared", cleared),
    ):
        mean = sum(per_repeat) / 2
        std = math.sqrt(sum((v - mean) ** 2 for v in per_repeat) / 2)
        assert out[metric]["mean"] == pytest.approx(mean)
        assert out[metric]["std"] == pytest.approx(std)
        assert out[metric]["per_repeat"] == pytest.approx(per_repeat)
    assert out["objects"] == 10 and out["attempts"] == 3 + 3 + 4 + 6
    assert out["repeats"] == 2 and out["episodes"] == 4


def test_aggregate_single_repeat_has_zero_std():
    out = aggregate([[score_episode([F, L(0)], 1)]])
    assert out["strict_success"] == {"mean": 0.0, "std": 0.0, "per_repeat": [0.0]}
    assert out["lifted_with_recovery"]["mean"] == 1.0 and out["lifted_with_recovery"]["std"] == 0.0


def test_aggregate_rejects_empty_input():
    with pytest.raises(ValueError):
        aggregate([])
    with pytest.raises(ValueError):
        aggregate([[]])


def test_mean_over_scenarios():
    a = aggregate([[score_episode([L(0)], 1)], [score_episode([F, F], 1)]])  # strict 1.0, 0.0
    b = aggregate([[score_episode([F, L(0)], 1)], [score_episode([L(0)], 1)]])  # strict 0.0, 1.0
    out = mean_over_scenarios([a, b])
    assert out["strict_success"]["mean"] == pytest.approx(0.5)
    assert out["strict_success"]["std"] == pytest.approx(0.0)  # each repeat averages to 0.5
    assert out["lifted_with_recovery"]["mean"] == pytest.approx(0.75)
    assert out["objects"] == 4 and out["attempts"] == 6 and out["scenarios"] == 2
    c = aggregate([[score_episode([L(0)], 1)]])  # different repeat count: mean of the stds
    mixed = mean_over_scenarios([a, c])
    assert mixed["strict_success"]["mean"] == pytest.approx(0.75)
    assert mixed["strict_success"]["std"] == pytest.approx((0.5 + 0.0) / 2)


def test_episode_score_is_a_plain_record():
    s = score_episode([L(0)], 1)
    assert s == EpisodeScore(
        objects=1, attempts=1, lifted_strict=1, lifted_with_recovery=1, cleared_vgn=1, attempts_vgn=1
    )
