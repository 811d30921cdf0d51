"""An evaluation killed part-way resumes from its episode journal and scores what an uninterrupted one does."""

from __future__ import annotations

import json

import pytest

from shared.evaluation.baselines import baseline_factory
from shared.evaluation.episode import evaluate_scenarios
from shared.evaluation.journal import EpisodeJournal
from shared.evaluation.outcomes import AttemptOutcome, EpisodeOutcome, episode_outcome
from shared.evaluation.scoring import EpisodeScore

SCORE = EpisodeScore(objects=3, attempts=4, lifted_strict=2, lifted_with_recovery=3, cleared_vgn=3, attempts_vgn=4)
LIFTS = (0, None, 2, 1)  # attempt k lifted object LIFTS[k] (None: a miss): 2 of 3 within 3 attempts, 3 within 6


def outcome(scene: int, repeat: int) -> EpisodeOutcome:
    attempts = [
        AttemptOutcome(k, o is not None, o, "lifted" if o is not None else "grasp-slipped", 0.01 * k)
        for k, o in enumerate(LIFTS)
    ]
    labels = {0: "red cube", 1: "blue L-shape", 2: "green T-shape"}
    return episode_outcome("prism-simple", scene, 0, "prism-simple/grasp-eval", repeat, repeat, labels, attempts)


def test_journal_round_trip_and_torn_tail(tmp_path):
    path = tmp_path / "eval.json.episodes.jsonl"
    j = EpisodeJournal(path, {"scenes": {"prism-simple": 2}, "policy": "p"})
    j.add(outcome(0, 1))
    j.add(outcome(1, 0))
    with open(path, "a") as f:
        f.write('{"scenario": "prism-simple", "scene": 1, "rep')  # killed mid-write
    again = EpisodeJournal(path, {"scenes": {"prism-simple": 2}, "policy": "p"})
    assert (
        len(again) == 2 and ("prism-simple", 0, 1) in again and again.outcomes[("prism-simple", 1, 0)] == outcome(1, 0)
    )
    assert again.outcomes[("prism-simple", 1, 0)].score() == SCORE
    assert ("prism-simple", 0, 0) not in again
    assert all(json.loads(line) for line in path.read_text().splitlines())  # the torn tail is gone
    forged = outcome(1, 1).to_record()
    forged["objects"][1]["lifted_at"] = 0  # disagrees with its attempts: not trusted
    with pytest.raises(ValueError, match="disagree"):
        EpisodeOutcome.from_record(forged)
    again.add(outcome(0, 0))
    assert len(EpisodeJournal(path, {"scenes": {"prism-simple": 2}, "policy": "p"})) == 3


def test_journal_of_other_settings_starts_afresh(tmp_path):
    path = tmp_path / "j.jsonl"
    first = EpisodeJournal(path, {"policy": "a"})
    first.add(outcome(0, 0))
    assert not first.stale  # a new file
    other = EpisodeJournal(path, {"policy": "b"})
    assert len(other) == 0 and other.stale  # a's episodes dropped, and said so
    again = EpisodeJournal(path, {"policy": "b"})
    assert len(again) == 0 and not again.stale  # b's header replaced a's episodes
    path.write_bytes(b"\xff\xfe not json")
    assert len(EpisodeJournal(path, {"policy": "b"})) == 0


def _mixed_factory(seed: int):
    """Scripted in repeat 0 (lifts objects), random in repeat 1 (lifts none): a resume that mixed up
    repeats or scenes would change the scores."""
    return baseline_factory("scripted" if seed == 0 else "random")(seed)


class _Killed(Exception):
    pass


@pytest.mark.slow
def test_killed_evaluation_resumes_to_the_uninterrupted_result(tmp_path):
    args = (["prism-simple", "prism-clutter"], 2, 2, _mixed_factory, 0)
    whole = evaluate_scenarios(*args, progress=False)
    journal = EpisodeJournal(tmp_path / "j.jsonl", {"run": "mixed"})
    played: list[tuple[str, int, int]] = []

    def kill_after_three(repeat, result):
        played.append((result.scenario, result.scene_index, repeat))
        if len(played) == 3:
            raise _Killed

    with pytest.raises(_Killed):
        evaluate_scenarios(*args, progress=False, journal=journal, on_episode=kill_after_three)
    assert len(journal) == 3  # each episode is journalled before anything else sees it
    resumed_journal = EpisodeJournal(tmp_path / "j.jsonl", {"run": "mixed"})
    replayed: list[tuple[str, int, int]] = []
    resumed = evaluate_scenarios(
        *args,
        progress=False,
        journal=resumed_journal,
        on_episode=lambda r, e: replayed.append((e.scenario, e.scene_index, r)),
    )
    assert resumed == whole
    assert len(replayed) == 8 - 3 and not set(replayed) & set(played)
    assert whole["scenarios"]["prism-simple"]["strict_success"]["mean"] > 0  # the scores are not all alike
