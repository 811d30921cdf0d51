"""Paired comparisons of grasp evaluations on synthetic outcomes whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from shared.evaluation.outcomes import AttemptOutcome, EpisodeOutcome, episode_outcome
from shared.evaluation.paired import (
    Pairs,
    compare,
    correct,
    design_effect,
    difference_interval,
    holm,
    match,
    mcnemar_exact,
    pairs_needed,
)


def episodes(lifted: np.ndarray, scenario: str = "prism-simple", planner_seed=lambda r: r) -> list[EpisodeOutcome]:
    """Episodes from a (scenes, repeats, objects) bool array: object o of a scene is lifted at
    attempt o when lifted[s, r, o] (strict), else every attempt up to 2n misses."""
    out = []
    scenes, repeats, n = lifted.shape
    for s in range(scenes):
        for r in range(repeats):
            attempts = []
            for o in range(n):
                hit = bool(lifted[s, r, o])
                attempts.append(AttemptOutcome(o, hit, o if hit else None, "lifted" if hit else "nothing-grasped", 0.0))
            labels = {o: f"red shape{o}" for o in range(n)}
            out.append(episode_outcome(scenario, s, 1, f"{scenario}/grasp-eval", r, planner_seed(r), labels, attempts))
    return out


def clustered(rng, scenes: int, p: float, shift: float = 0.0, spread: float = 1.5, objects: int = 3):
    """Outcomes of two models sharing each scene's difficulty (a random effect on the logit)."""
    logit = np.log(p / (1 - p)) + spread * rng.standard_normal((scenes, 1, 1))
    pa = 1 / (1 + np.exp(-(logit + shift)))
    pb = 1 / (1 + np.exp(-logit))
    u = rng.random((scenes, 2, objects))  # the same draw for both where they agree on difficulty
    return u < pa, u < pb, pa, pb


def test_identical_models_cover_zero_and_are_equivalent():
    lifted = np.random.default_rng(0).random((20, 2, 3)) < 0.5
    a = b = episodes(lifted)
    (c,) = correct([compare("a", "b", match(a, b, "strict_success"), "strict_success", "all")])
    assert c.difference == 0 and c.low <= 0 <= c.high and c.p == 1.0 and c.p_holm == 1.0
    assert c.a_only == c.b_only == 0 and c.objects == 20 * 2 * 3 and c.scenes == 20
    assert not c.distinguishable and c.equivalent and c.decision() == "equivalent within ±0.10"


def test_the_three_answers():
    rng = np.random.default_rng(11)
    # equivalent: two models of equal skill that disagree on a few objects, many scenes
    base = rng.random((150, 1, 3)) < 0.5
    flip = rng.random(base.shape) < 0.06
    (eq,) = correct(
        [compare("a", "b", match(episodes(base), episodes(base ^ flip), "strict_success"), "strict_success", "x")]
    )
    assert -0.10 < eq.low90 <= eq.high90 < 0.10 and not eq.distinguishable
    assert eq.decision() == "equivalent within ±0.10"
    # undecided: the same kind of models on a handful of scenes: the interval reaches past the margin
    few = rng.random((6, 1, 3)) < 0.5
    other = few ^ (rng.random(few.shape) < 0.4)
    (un,) = correct([compare("a", "b", match(episodes(few), episodes(other), "strict_success"), "strict_success", "x")])
    assert not un.distinguishable and not un.equivalent and un.decision() == "undecided"
    assert not un.detectable < 0.10  # a handful of scenes cannot detect 0.10 (nan or more)
    # distinguishable: one model lifts everything the other does and 40 % more
    weak = rng.random((60, 1, 3)) < 0.3
    strong = weak | (rng.random(weak.shape) < 0.6)
    (di,) = correct(
        [compare("s", "w", match(episodes(strong), episodes(weak), "strict_success"), "strict_success", "x")]
    )
    assert di.decision() == "distinguishable" and di.low > 0.10 and di.detectable < di.difference


def test_exact_power_matches_simulated_paired_draws():
    """Independent truth: draw paired outcomes, run exact McNemar, count rejections."""
    from shared.evaluation.paired import exact_power

    rng = np.random.default_rng(12)
    for pairs, psi, delta in ((194, 0.25, 0.10), (60, 0.4, 0.2), (300, 0.2, 0.0)):
        u = rng.random((2000, pairs))
        a_only = (u < (psi + delta) / 2).sum(1)
        b_only = ((u >= (psi + delta) / 2) & (u < psi)).sum(1)
        simulated = np.mean([mcnemar_exact(int(x), int(y)) < 0.05 for x, y in zip(a_only, b_only)])
        assert exact_power(pairs, psi, delta) == pytest.approx(simulated, abs=0.03)  # 3 standard errors
    # the sizing the small preset was chosen by: 194 pairs at 25 % disagreement has power 0.77, not 0.80
    assert 0.76 < exact_power(194, 0.25, 0.10) < 0.78


def test_a_rate_of_zero_or_one_gets_an_exact_interval():
    from shared.evaluation.paired import rate_interval

    none = np.zeros(60, dtype=bool)
    low, high = rate_interval(Pairs(none, none, np.repeat(np.arange(20), 3)), np.random.default_rng(0))
    assert low == 0.0 and high == pytest.approx(1 - 0.025 ** (1 / 60))  # Clopper-Pearson with no success
    every = np.ones(60, dtype=bool)
    low, high = rate_interval(Pairs(every, every, np.repeat(np.arange(20), 3)), np.random.default_rng(0))
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / 60))


def test_under_no_difference_the_mcnemar_p_is_not_anticonservative():
    rng = np.random.default_rng(1)
    ps = []
    for _ in range(400):  # independent models of equal skill: the discordant objects split 1/2
        a, b = rng.random(120) < 0.5, rng.random(120) < 0.5
        ps.append(mcnemar_exact(int(np.sum(a & ~b)), int(np.sum(~a & b))))
    ps = np.array(ps)
    for level in (0.05, 0.2, 0.5):  # exact McNemar is discrete, so at most the level, and close to it
        assert level - 0.1 < np.mean(ps < level) <= level + 0.03
    assert np.mean(ps) == pytest.approx(0.5, abs=0.07)


def test_a_model_that_is_always_better_is_distinguishable():
    rng = np.random.default_rng(2)
    b = rng.random((30, 2, 3)) < 0.3
    a = np.ones_like(b)
    (c,) = correct([compare("a", "b", match(episodes(a), episodes(b), "strict_success"), "strict_success", "all")])
    assert c.b_only == 0 and c.a_only == int((~b).sum())
    assert c.difference == pytest.approx(1 - b.mean()) and c.low > 0.5 and c.p < 1e-10
    assert c.distinguishable and c.detectable < c.difference


def test_cluster_bootstrap_interval_covers_the_true_difference_near_95_percent():
    rng = np.random.default_rng(3)
    covered, runs = 0, 150
    for _ in range(runs):
        a, b, pa, pb = clustered(rng, scenes=60, p=0.4, shift=0.6)
        truth = float(pa.mean() - pb.mean())  # the expected difference over these scenes
        low, high, _ = difference_interval(
            Pairs(a.ravel(), b.ravel(), np.repeat(np.arange(60), 6)), np.random.default_rng(rng.integers(1 << 30))
        )
        covered += low <= truth <= high
    assert 0.90 <= covered / runs <= 0.99


def test_only_objects_played_with_the_same_planner_seed_are_paired():
    lifted = np.random.default_rng(4).random((5, 2, 3)) < 0.5
    a = episodes(lifted)
    b = episodes(lifted, planner_seed=lambda r: 7 if r == 1 else r)  # repeat 1 used another seed
    pairs = match(a, b, "strict_success")
    assert pairs.a.size == 5 * 3 and pairs.scenes == 5
    other = episodes(lifted, scenario="prism-clutter")
    assert match(a + other, a + other, "strict_success", scenario="prism-clutter").a.size == 5 * 2 * 3
    with pytest.raises(ValueError, match="share no objects"):
        compare("a", "b", match(a, other, "strict_success"), "strict_success", "all")


def test_only_objects_of_the_same_scene_are_paired_and_other_objects_are_an_error():
    from dataclasses import replace

    lifted = np.random.default_rng(7).random((4, 1, 3)) < 0.5
    a = episodes(lifted)
    moved = [replace(e, scene_seed=99) for e in a]  # the same indices, other scenes
    assert match(a, moved, "strict_success").a.size == 0
    relabelled = [replace(e, objects=tuple(replace(o, label="Ycb other") for o in e.objects)) for e in a]
    with pytest.raises(ValueError, match="objects differ"):
        match(a, relabelled, "strict_success")


def test_holm_matches_a_worked_example():
    # sorted: .005 x 4 = .02, .01 x 3 = .03, .03 x 2 = .06, .04 x 1 = .04 -> raised to .06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.9, 0.8]) == [1.0, 1.0] and holm([]) == []


def test_sample_size_is_exact_power_not_the_normal_approximation():
    from shared.evaluation.paired import exact_power

    # Connor (1987)'s formula gives 155 and 234 pairs for 0.10 at 20 % and 30 % disagreement; exact
    # McNemar needs more, and from there on its power stays at 0.8
    for psi, connor in ((0.20, 155), (0.30, 234)):
        n = pairs_needed(0.10, psi)
        assert n > connor and exact_power(connor, psi, 0.10) < 0.8
        assert all(exact_power(n + k, psi, 0.10) >= 0.8 for k in range(0, 20, 3))
    assert pairs_needed(0.05, 0.20) > 4 * 150
    assert pairs_needed(0.10, 0.20, design_effect=2.0) == 2 * pairs_needed(0.10, 0.20)
    with pytest.raises(ValueError):
        pairs_needed(0.3, 0.2)


def test_clustered_outcomes_have_a_design_effect_above_one():
    rng = np.random.default_rng(5)
    a, b = rng.random(480) < 0.5, rng.random(480) < 0.5  # every object on its own
    independent = compare("a", "b", Pairs(a, b, np.repeat(np.arange(80), 6)), "strict_success", "x")
    # whole scenes agree or disagree together: one draw per scene copied to its six objects
    a1, b1 = rng.random(80) < 0.5, rng.random(80) < 0.5
    together = compare(
        "a", "b", Pairs(np.repeat(a1, 6), np.repeat(b1, 6), np.repeat(np.arange(80), 6)), "strict_success", "x"
    )
    assert design_effect(together) > 3 * design_effect(independent)


def test_report_section_decides_on_synthetic_evaluations(tmp_path):
    import sys
    from pathlib import Path

    from shared.evaluation.outcomes import save_evaluation
    from shared.evaluation.scoring import aggregate
    from shared.studies.paired_report import section

    sys.path.insert(0, str(Path(__file__).parent))
    from report_check import check_intervals

    rng = np.random.default_rng(6)
    weak = rng.random((40, 2, 3)) < 0.3
    models = {"strong": np.ones_like(weak), "weak": weak, "twin": weak}
    for name, lifted in models.items():
        eps = episodes(lifted)
        per = aggregate([[e.score() for e in eps if e.repeat == r] for r in (0, 1)])
        scen = {m: {"mean": per[m]["mean"], "std": per[m]["std"]} for m in ("strict_success", "lifted_with_recovery")}
        save_evaluation(
            tmp_path / "grasp" / f"{name}.json",
            {"scenarios": {"prism-simple": scen}, "mean": scen, "episodes": [e.to_record() for e in eps]},
        )
    text = "\n".join(section(tmp_path, [(n, Path("grasp") / f"{n}.json") for n in [*models, "absent"]]))
    assert "absent" not in text  # never evaluated: no row, no complaint
    pairs = {ln.split(" | ")[0].strip("| "): ln for ln in text.splitlines() if " - " in ln and "| prism-simple |" in ln}
    assert "| distinguishable |" in pairs["strong - weak"] and "| distinguishable |" in pairs["strong - twin"]
    assert "equivalent within ±0.10" in pairs["weak - twin"] and "+0.00 [+0.00, +0.00]" in pairs["weak - twin"]
    assert check_intervals(tmp_path, "### Intervals and paired comparisons\n" + text.split("\n", 1)[1]) == 2 * 3 + 2 * 3


def test_report_sizes_itself_from_its_own_disagreement(tmp_path):
    from pathlib import Path

    from shared.evaluation.outcomes import save_evaluation
    from shared.studies.paired_report import section

    rng = np.random.default_rng(8)
    for name in ("a", "b"):  # two independent models of equal skill: about half the objects disagree
        eps = episodes(rng.random((30, 1, 3)) < 0.5)
        save_evaluation(
            tmp_path / f"{name}.json", {"scenarios": {}, "mean": {}, "episodes": [e.to_record() for e in eps]}
        )
    text = "\n".join(section(tmp_path, [("a", Path("a.json")), ("b", Path("b.json"))]))
    line = next(ln for ln in text.splitlines() if ln.startswith("Sizing (prism-simple"))
    disagree = int(line.split("disagree on ")[1].split("%")[0])
    assert 35 <= disagree <= 65
    need = int(line.split("need about ")[1].split(" ")[0])
    assert need >= paired_needed_floor(disagree / 100) and "this evaluation had 90." in line


def paired_needed_floor(disagreement: float) -> int:
    return pairs_needed(0.10, disagreement)  # the design effect only raises it


def test_a_handful_of_objects_that_all_agree_is_not_equivalence():
    """Both models fail all 11 objects: the bootstrap is a point mass at 0, but 11 objects cannot show
    that the models differ by less than 0.10; 300 that all agree can."""
    few = episodes(np.zeros((11, 1, 1), dtype=bool))
    (c,) = correct([compare("a", "b", match(few, few, "strict_success"), "strict_success", "x")])
    assert c.difference == 0 and c.low90 == pytest.approx(-0.238, abs=0.01) and c.high90 == -c.low90
    assert not c.equivalent and c.decision() == "undecided"
    many = episodes(np.zeros((100, 1, 3), dtype=bool))
    (m,) = correct([compare("a", "b", match(many, many, "strict_success"), "strict_success", "x")])
    assert m.equivalent and m.high90 < 0.02
