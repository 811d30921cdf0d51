"""Language-conditioned evaluation (thesis table 5.7): the metric logic on scripted outcomes, the
scenes it plays, and the random baseline end to end in simulation."""

from __future__ import annotations

import numpy as np

from shared.evaluation.language import (
    MIN_OBJECTS,
    PromptOutcome,
    confusion,
    evaluate_language,
    full_prompt,
    language_scenes,
    rates,
    summary,
)
from shared.language.prompts import Prompt

RED_L = Prompt(0, "pick up", "the", "red", "L-shape")


def test_language_metrics_on_scripted_outcomes():
    """A grasp near the wrong colour but the right shape counts for shape only; success is the lift."""
    outcomes = [
        PromptOutcome(RED_L, True, 0, "red", "L-shape"),  # all right
        PromptOutcome(RED_L, True, 1, "blue", "L-shape"),  # shape only
        PromptOutcome(RED_L, False, 2, "red", "cross"),  # colour only, nothing lifted
        PromptOutcome(RED_L, False, 3, "green", "block"),  # nothing
    ]
    assert [o.matches for o in outcomes][1] == {"success": True, "colour": False, "shape": True, "both": False}
    assert rates(outcomes) == {"success": 0.5, "colour": 0.5, "shape": 0.5, "both": 0.25}
    counts = confusion(outcomes, "shape", ["L-shape", "cross", "block"])
    assert counts == [[2, 1, 1], [0, 0, 0], [0, 0, 0]]
    both = summary([outcomes, outcomes[:1]])
    assert both["both"]["mean"] == (0.25 + 1.0) / 2 and both["both"]["std"] == 0.375 and both["prompts"] == 5


def test_language_prompts_name_colour_and_shape():
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = full_prompt({"kind": "prism", "prism": {"shape": "U-shape", "colour": "orange"}}, 3, rng)
        assert (p.colour, p.shape, p.object) == ("orange", "U-shape", 3) and p.text.endswith("orange U-shape")


def test_language_scenes_hold_two_to_five_objects_and_are_reproducible():
    first = []
    for index, scene in language_scenes(0, 4, 40, 30):
        first.append((index, sorted(r["prism"]["shape"] for r in scene.objects.values())))
        assert MIN_OBJECTS <= len(scene.objects) <= 5
        scene.close()
    again = []
    for index, scene in language_scenes(0, 4, 40, 30):
        again.append((index, sorted(r["prism"]["shape"] for r in scene.objects.values())))
        scene.close()
    assert first == again and len({i for i, _ in first}) == 4


def test_language_random_baseline_counts_every_pick_as_lifted():
    result = evaluate_language(None, 3, 2, 0, width=40, height=30, progress=False)
    assert result["success"]["mean"] == 1.0 and result["prompts"] >= 2 * 3 * MIN_OBJECTS
    assert 0 <= result["both"]["mean"] <= result["shape"]["mean"] <= 1
    shape = np.asarray(result["confusion"]["shape"]["counts"])
    assert shape.sum() == result["prompts"]  # every prompt lands in one cell
    kept = result["outcomes"]  # every prompt, with the scene, repeat and turn it came from
    assert len(kept) == result["prompts"] and {o["repeat"] for o in kept} == {0, 1}
    assert {o["seed_stream"] for o in kept} == {"prism-simple/language-eval"}
    per_scene = {(o["repeat"], o["scene"]): [] for o in kept}
    for o in kept:
        per_scene[(o["repeat"], o["scene"])].append(o["turn"])
    assert all(turns == list(range(len(turns))) for turns in per_scene.values())
    assert {s for r, s in per_scene if r == 0} == {s for r, s in per_scene if r == 1}  # the same scenes
