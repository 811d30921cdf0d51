"""Prompts (thesis 5.2.2): their proportions over many draws, their determinism, their words."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.prisms import PALETTE, PRISM_SHAPES
from shared.language.prompts import VERBS, Prompt, demonstration_prompts, draw_prompt, indefinite_article, strip_article


def scene_record(scene: int = 0, objects: int = 4) -> dict:
    shapes, colours = list(PRISM_SHAPES), list(PALETTE)
    objs = [  # as scenarios write them
        {"kind": "prism", "prism": {"shape": shapes[k % len(shapes)], "colour": colours[(3 * k) % len(colours)]}}
        for k in range(objects)
    ]
    return {"scene_index": scene, "objects": objs, "demos": [{"object": k} for k in range(objects)]}


def test_prompt_proportions_over_many_draws():
    rng = np.random.default_rng(0)
    n = 20000
    prompts = [draw_prompt({"shape": "L-shape", "colour": "red"}, 0, rng) for _ in range(n)]
    shape = np.mean([p.shape is not None for p in prompts])
    colour_given_shape = np.mean([p.colour is not None for p in prompts if p.shape is not None])
    assert abs(shape - 0.8) < 0.01 and abs(colour_given_shape - 0.8) < 0.012
    assert all(p.colour == "red" for p in prompts if p.shape is None)  # "object" always has its colour
    verbs = {v: np.mean([p.verb == v for p in prompts]) for v in VERBS}
    assert all(abs(f - 1 / 3) < 0.015 for f in verbs.values())
    assert np.mean([p.article == "the" for p in prompts]) == pytest.approx(0.5, abs=0.015)


def test_prompts_are_deterministic_per_seed_scene_and_demonstration():
    a = demonstration_prompts(scene_record(5), seed=3)
    assert a == demonstration_prompts(scene_record(5), seed=3)
    assert [p.object for p in a] == [0, 1, 2, 3]
    others = [demonstration_prompts(scene_record(5), seed=s) for s in range(4, 12)]
    assert any(o != a for o in others)
    # a scene's prompts do not depend on which scenes were drawn before it
    assert demonstration_prompts(scene_record(6), seed=3) == demonstration_prompts(scene_record(6), seed=3)


def test_prompt_words_and_record_round_trip():
    p = Prompt(2, "pick up", "the", "red", "L-shape")
    assert (p.text, p.query) == ("pick up the red L-shape", "pick up red l-shape")
    assert strip_article("Pick up  the Red L-shape") == p.query  # a user's prompt, as CLIP is given it
    q = Prompt(0, "take", "an", "orange", None)
    assert (q.text, q.query) == ("take an orange object", "take orange object")
    assert Prompt(1, "grasp", "a", None, "block-ring").text == "grasp a block ring"
    assert Prompt.from_record(p.to_record()) == p and p.to_record()["text"] == p.text
    assert [indefinite_article(w) for w in ("orange", "object", "L-shape", "U-shape", "red")] == [
        "an",
        "an",
        "an",
        "a",
        "a",
    ]


def test_prompts_need_a_prism():
    with pytest.raises(ValueError, match="prismatic"):
        draw_prompt({"kind": "ycb", "name": "YcbBanana"}, 0, np.random.default_rng(0))


def test_prompt_colours_are_the_palettes_names():
    words = {p.colour for s in range(50) for p in demonstration_prompts(scene_record(s, 6), seed=0) if p.colour}
    assert words <= set(PALETTE) and len(words) > 3
