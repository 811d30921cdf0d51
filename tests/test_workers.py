"""Episodes in worker processes (`--workers`): the same per-object outcomes for any N, a dead worker
named in one line with its finished episodes kept, and a resume with another N."""

from __future__ import annotations

import dataclasses
import gzip
import json
import os

import pytest
import torch

from shared.base.errors import UserError
from shared.commands import main as fedgrasp
from shared.config.presets import get_preset
from shared.evaluation.baselines import baseline_factory
from shared.evaluation.episode import evaluate_scenarios
from shared.evaluation.journal import EpisodeJournal
from shared.evaluation.model_planner import model_planner_factory
from shared.evaluation.workers import WorkerDied, resolve_workers
from shared.grasp.model import GraspValueModel
from shared.nerf.model import MVNeRF


def _model() -> GraspValueModel:
    torch.manual_seed(0)
    model = GraspValueModel.create(MVNeRF(get_preset("tiny").nerf), 1, "dgrasp")
    model.freeze_backbone()
    model.readout.eval()
    return model


def test_the_policy_plays_the_same_episodes_in_two_workers_as_in_one():
    """The records hold every attempt's TCP distance to the object: a planned pose that moved by a
    rounding would show. One worker runs torch on 2 threads here, each of two workers on 1."""
    cfg = dataclasses.replace(get_preset("tiny").policy, candidates=16, batch=16, steps=3)
    factory = model_planner_factory(_model(), cfg)
    args = (["prism-simple"], 3, 1, factory, 4)
    one = evaluate_scenarios(*args, progress=False, workers=1)
    two = evaluate_scenarios(*args, progress=False, workers=2)
    assert one["episodes"] == two["episodes"]  # record by record
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)  # the aggregates too
    assert sum(len(e["attempts"]) for e in one["episodes"]) >= 3


def _mixed_factory(seed: int):
    """Scripted in repeat 0 (lifts objects), random in repeat 1: scores that show a mixed-up episode."""
    return baseline_factory("scripted" if seed == 0 else "random")(seed)


@pytest.mark.slow
def test_a_dead_worker_is_named_and_a_resume_with_another_count_finishes(tmp_path, monkeypatch):
    scenes = ["prism-simple", "prism-clutter"]
    whole = evaluate_scenarios(scenes, 2, 2, _mixed_factory, 0, progress=False)
    flag = tmp_path / "die"
    flag.touch()
    import shared.evaluation.episode as episode_module

    real = episode_module._one_episode

    def one_episode(cfg, *rest):  # the worker process that plays prism-clutter scene 1 dies at once
        if flag.exists() and (cfg.scenario, cfg.scene_index) == ("prism-clutter", 1):
            os._exit(3)
        return real(cfg, *rest)

    monkeypatch.setattr(episode_module, "_one_episode", one_episode)  # the forked workers inherit it
    journal = EpisodeJournal(tmp_path / "j.jsonl", {"run": "mixed"})
    with pytest.raises(WorkerDied, match=r"died \(exit code 3\) while playing prism-clutter scene 1 repeat \d"):
        evaluate_scenarios(scenes, 2, 2, _mixed_factory, 0, progress=False, journal=journal, workers=2)
    kept = len(journal)
    assert 0 < kept < 8  # the episodes finished before the death, nothing of the one it was playing
    lines = (tmp_path / "j.jsonl").read_text().splitlines()
    assert len(lines) == 1 + kept and all(json.loads(line) for line in lines)
    flag.unlink()
    resumed = evaluate_scenarios(
        scenes,
        2,
        2,
        _mixed_factory,
        0,
        progress=False,
        journal=EpisodeJournal(tmp_path / "j.jsonl", {"run": "mixed"}),
        workers=3,
    )
    assert resumed == whole


def test_eval_grasp_workers_write_the_same_file(tmp_path):
    outs = []
    for n in ("1", "2"):
        out = tmp_path / f"w{n}.json"
        argv = ["eval-grasp", "--baseline", "scripted", "--scenarios", "prism-simple", "--scenes", "2"]
        assert fedgrasp([*argv, "--workers", n, "--out", str(out)]) == 0
        outs.append(out)
    a, b = (json.loads(o.read_text()) for o in outs)
    assert a.pop("episodes_file") == "w1.episodes.jsonl.gz" and b.pop("episodes_file") == "w2.episodes.jsonl.gz"
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    per_object = [gzip.decompress((tmp_path / f"w{n}.episodes.jsonl.gz").read_bytes()) for n in "12"]
    assert per_object[0] == per_object[1] and per_object[0].count(b"\n") == 2
    assert not list(tmp_path.glob("*.episodes.jsonl"))  # the journals are gone once the evaluation is written


def test_worker_counts():
    assert resolve_workers(4, 2) == 2  # never more workers than episodes
    assert resolve_workers(1, 10) == 1
    assert resolve_workers("auto", 10) >= 1
    for bad in (0, -1, "two", True):
        with pytest.raises(UserError, match="--workers"):
            resolve_workers(bad, 10)
    with pytest.raises(SystemExit):
        fedgrasp(["eval-grasp", "--baseline", "random", "--workers", "0", "--out", "x.json"])


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    from scenarios.cli import main as scenarios_main
    from shared.evaluation.tuning import held_out_records

    data = tmp_path_factory.mktemp("held") / "held.mcap"
    argv = ["render", "--scenario", "prism-simple", "--scenes", "2", "--seed", "7", "--no-demos", "--out", str(data)]
    assert scenarios_main(argv) == 0
    return held_out_records(data)


def _scripted_or_random(cfg, seed: int):
    """Scripted with even seeds (lifts objects), random with odd ones: a mixed-up repeat shows."""
    return baseline_factory("scripted" if seed % 2 == 0 else "random")(seed)


def test_a_tuning_trial_scores_the_same_in_two_workers_as_played_by_hand(held_out):
    from shared.evaluation.episode import play_episode
    from shared.evaluation.scoring import aggregate
    from shared.evaluation.tuning import recorded_scene, strict_success

    cfg = get_preset("tiny").policy
    by_hand = []
    for r in range(2):
        scores = []
        for record in held_out:
            scene = recorded_scene(record, 80, 60)
            try:
                scores.append(play_episode(scene, _scripted_or_random(cfg, 4 + r)).score)
            finally:
                scene.close()
        by_hand.append(scores)
    expected = float(aggregate(by_hand)["strict_success"]["mean"])
    assert expected > 0  # the scripted repeat lifts something: a score that can differ
    for workers in (1, 2):
        assert strict_success(held_out, _scripted_or_random, cfg, 2, 4, 80, 60, None, workers) == expected


def test_diagnosis_is_the_same_for_any_worker_count():
    """The inspecting planners' logs travel back from the workers with the outcomes."""
    from shared.evaluation.inspecting_planner import policy_diagnostics

    cfg = dataclasses.replace(get_preset("tiny").policy, candidates=16, batch=16, steps=2)
    args = (_model(), cfg, ["prism-simple"], 2, 0)
    one, two = (policy_diagnostics(*args, width=80, height=60, scene_seed=4000, workers=n) for n in (1, 2))
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
    for start in ("uniform_start", "demonstration_start"):
        logged = one[start]["per_attempt"]["attempts"]
        assert logged == sum(len(e["attempts"]) for e in one[start]["episodes"]) >= 2
