"""A finished grasp evaluation grown with new scenes: only those are played, and the result is the
evaluation of as many scenes run in one go, object for object (scene i depends on i alone)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

import shared.evaluation.baselines as baselines
from shared.base.errors import UserError
from shared.config.presets import get_preset
from shared.evaluation.outcomes import load_episodes
from shared.studies.grown_evaluation import KEY, grown_preset, stage_suffix
from shared.studies.stages import Setup, evaluate_baseline, reopen_evaluation


def _setup(ycb_root, prism_simple: int) -> Setup:
    p = get_preset("tiny")
    return Setup(replace(p, compare=replace(p.compare, grasp_scenes=prism_simple, other_grasp_scenes=1)), str(ycb_root))


def test_a_grown_evaluation_plays_only_its_new_scenes_and_equals_one_run_of_them_all(tmp_path, ycb_root, monkeypatch):
    built: list[int] = []
    real = baselines.baseline_factory

    def counting(name):
        factory = real(name)
        return lambda seed: (built.append(seed), factory(seed))[1]

    monkeypatch.setattr(baselines, "baseline_factory", counting)
    small, large = _setup(ycb_root, 1), _setup(ycb_root, 3)
    grown = tmp_path / "grown" / "random-eval.json"
    evaluate_baseline(small, "random", 1, grown)
    assert len(built) == 4  # one scene of each scenario
    assert not reopen_evaluation(small, grown)  # as many scenes as asked: left as it is
    assert reopen_evaluation(large, grown) and not grown.exists()
    assert reopen_evaluation(large, grown) is False  # reopened once; a second start finds the journal
    built.clear()
    evaluate_baseline(large, "random", 1, grown)
    assert len(built) == 2  # prism-simple's scenes 1 and 2 only

    direct = tmp_path / "direct" / "random-eval.json"
    evaluate_baseline(large, "random", 1, direct)
    a, b = load_episodes(grown), load_episodes(direct)
    assert [e.key for e in a] == [e.key for e in b] and len(a) == 6
    assert [e.to_record() for e in a] == [e.to_record() for e in b]
    assert json.loads(grown.read_text())["settings"] == json.loads(direct.read_text())["settings"]
    with pytest.raises(UserError, match="never drops"):
        reopen_evaluation(small, grown)


def test_scene_counts_grow_stick_and_never_shrink(tmp_path):
    tiny, marker = get_preset("tiny"), tmp_path / "compare.json"
    same, grown = grown_preset(tiny, marker, None, None)
    assert same == tiny and grown == {} and stage_suffix(grown) == ""
    bigger, grown = grown_preset(tiny, marker, 3, None)
    # tiny gives every scenario grasp_scenes: growing prism-simple alone keeps the others' count
    assert grown == {"grasp_scenes": 3} and bigger.compare.scenes("prism-simple") == 3
    assert bigger.compare.scenes("ycb-clutter") == tiny.compare.scenes("ycb-clutter")
    assert stage_suffix(grown) == ", grown to 3 prism-simple scenes"
    marker.write_text(json.dumps({KEY: grown}))
    again, kept = grown_preset(tiny, marker, None, None)  # a resume without the option keeps the growth
    assert kept == grown and again.compare.scenes("prism-simple") == 3
    with pytest.raises(UserError, match="--grasp-scenes 2: this evaluation has 3 already"):
        grown_preset(tiny, marker, 2, None)
    with pytest.raises(UserError, match="--other-grasp-scenes 0"):
        grown_preset(get_preset("small"), tmp_path / "none.json", None, 0)
