"""A study report's paired comparisons (`shared.evaluation.paired`) and per-model intervals, as markdown.

Every grasp evaluation of a study keeps its per-object outcomes beside its JSON; for each pair of
models the report lists, per scenario and over all scenarios, the difference in a success rate
with its cluster-bootstrap interval, the exact McNemar p, Holm's p across the pairs of that scope,
the decision, and the smallest difference the evaluation could have detected.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shared.base.errors import UserError
from shared.config.scenario_names import SCENARIOS
from shared.evaluation import paired
from shared.evaluation.outcomes import EpisodeOutcome, load_episodes, outcomes_path

TITLES = {"strict_success": "strict success", "lifted_with_recovery": "lifted with recovery"}
ALL = "all"


def _episodes(run_dir: Path, models: Sequence[tuple[str, Path]]) -> tuple[dict[str, list[EpisodeOutcome]], list[str]]:
    got, missing = {}, []
    for label, source in models:
        if not (run_dir / source).exists():
            continue  # not evaluated in this study
        try:
            got[label] = load_episodes(run_dir / source)
        except UserError:
            missing.append(label)
    return got, missing


def _scopes(episodes: dict[str, list[EpisodeOutcome]]) -> list[str]:
    present = [s for s in SCENARIOS if any(e.scenario == s for eps in episodes.values() for e in eps)]
    return present + [ALL] if len(present) > 1 else present


def _scope(scope: str) -> str | None:
    return None if scope == ALL else scope


def interval_cell(episodes: list[EpisodeOutcome], metric: str, scope: str) -> str:
    """The rate "rate [low, high]": the rate with its 95 % cluster-bootstrap interval over scenes."""
    pairs = paired.match(episodes, episodes, metric, _scope(scope))
    if pairs.a.size == 0:
        return "n/a"
    low, high = paired.rate_interval(pairs, np.random.default_rng(0))
    return f"{pairs.a.mean():.2f} {interval(low, high, signed=False)}"


def interval(low: float | None, high: float | None, signed: bool = True) -> str:
    """ "[low, high]", or "[n/a]" when there was nothing to resample (one scene)."""
    if low is None or high is None or math.isnan(low):
        return "[n/a]"
    return f"[{low:+.2f}, {high:+.2f}]" if signed else f"[{low:.2f}, {high:.2f}]"


def gap_cell(gap: dict | None) -> str:
    """A paired difference and its 90 % interval ("+0.12 [+0.03, +0.21]"), or "-" where there is none
    (the reference point itself)."""
    return "-" if gap is None else f"{gap['difference']:+.2f} {interval(gap['low90'], gap['high90'])}"


def size(value: float | None) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.2f}"


def comparisons(
    episodes: dict[str, list[EpisodeOutcome]], pairs: Sequence[tuple[str, str]], metric: str
) -> list[paired.Comparison]:
    """Every pair in every scope, Holm-corrected across the pairs of each scope."""
    out = []
    for scope in _scopes(episodes):
        family = []
        for a, b in pairs:
            matched = paired.match(episodes[a], episodes[b], metric, _scope(scope))
            if matched.a.size:
                family.append(paired.compare(a, b, matched, metric, scope))
        out += paired.correct(family)
    return out


def section(
    run_dir: Path,
    models: Sequence[tuple[str, Path]],
    pairs: Sequence[tuple[str, str]] | None = None,
    metrics: Sequence[str] = paired.METRICS,
) -> list[str]:
    """Markdown: per metric, each model's rates with intervals, then the paired comparisons of
    `pairs` (default: every pair of `models`) among those whose outcomes are on disk."""
    episodes, missing = _episodes(run_dir, models)
    wanted = list(pairs) if pairs is not None else list(itertools.combinations([m for m, _ in models], 2))
    wanted = [(a, b) for a, b in wanted if a in episodes and b in episodes]
    if not episodes and not missing:
        return []  # nothing evaluated yet
    lines = ["### Intervals and paired comparisons", ""]
    if missing:
        lines += [f"No per-object outcomes for {', '.join(missing)} (evaluated before they were kept).", ""]
    if not episodes:
        return lines
    scopes = _scopes(episodes)
    lines += [
        "Rates over objects (all repeats) with 95 % intervals from a cluster bootstrap over scenes (a scene's "
        "objects resampled together, "
        f"{paired.RESAMPLES} resamples). Each pair is compared on the same objects (same scenes, same planner "
        "seeds): the difference A - B with its bootstrap interval, the exact McNemar test on the objects only "
        "one of them lifted (A only / B only), and Holm's correction across the pairs of each scenario row ('all': every scenario's objects pooled, "
        "not the tables' unweighted mean over scenarios). "
        f"Each pair gets one of three answers: *distinguishable* when Holm's p < {paired.ALPHA} and the 95 % "
        f"interval excludes 0; *equivalent within ±{paired.MARGIN:.2f}* when two one-sided tests at "
        f"{paired.ALPHA} reject a difference of {paired.MARGIN:.2f} or more (the 90 % interval of the same "
        f"bootstrap lies inside ±{paired.MARGIN:.2f}); else *undecided*. *detectable* is the smallest "
        f"difference this evaluation finds with power {paired.POWER}: exact McNemar power (conditional "
        "binomial) at Holm's strictest level on the objects divided by the design effect, at the measured "
        "disagreement. A rate of 0 or 1 gets the exact Clopper-Pearson interval of its objects. With a few "
        "scenes an interval is itself uncertain: read those rows as sizes, not decisions. n/a: one scene "
        "leaves the bootstrap nothing to resample, or no difference this size can detect.",
        "",
    ]
    sources = [f"`{outcomes_path(source)}`" for label, source in models if label in episodes]
    lines += ["Outcomes from: " + ", ".join(sources), ""]
    found = {metric: comparisons(episodes, wanted, metric) for metric in metrics}
    for metric in metrics:
        lines += metric_tables(episodes, scopes, found[metric], metric)
    return lines + sizing(found.get("strict_success", []), scopes[0] if scopes else None)


SIZED_DIFFERENCE = 0.10  # the difference an evaluation is sized for (the comparison's question)


def sizing(strict: list[paired.Comparison], scope: str | None) -> list[str]:
    """What this evaluation says about its own size: the pairs' disagreement on the first scenario's
    objects, the design effect the bootstrap measured, and the paired objects a difference of 0.10
    would need at power 0.8 (exact McNemar power, `paired.pairs_needed`) against the objects it had."""
    found = [c for c in strict if c.scope == scope and c.standard_error > 0]
    if not found:
        return []
    disagreement = float(np.median([c.disagreement for c in found]))
    effect = float(np.median([paired.design_effect(c) for c in found]))
    objects = found[0].objects
    head = (
        f"Sizing ({scope}, strict success, the median over the pairs): the models disagree on "
        f"{disagreement:.0%} of the objects, with a design effect of {effect:.2f} from objects sharing a scene"
    )
    if disagreement <= SIZED_DIFFERENCE:
        return [f"{head}; too little disagreement to size a difference of {SIZED_DIFFERENCE:.2f} by.", ""]
    need = paired.pairs_needed(SIZED_DIFFERENCE, disagreement, effect)
    return [
        f"{head}. Telling apart a difference of {SIZED_DIFFERENCE:.2f} at power {paired.POWER} would need about "
        f"{need} paired objects; this evaluation had {objects}.",
        "",
    ]


def metric_tables(
    episodes: dict[str, list[EpisodeOutcome]], scopes: list[str], found: list[paired.Comparison], metric: str
) -> list[str]:
    """One metric's two tables: each model's rates with intervals, and the pairs."""
    lines = [
        f"#### {TITLES[metric]}: each model",
        "",
        "| model | " + " | ".join(scopes) + " |",
        "|---|" + "---:|" * len(scopes),
        *[
            f"| {m} | " + " | ".join(interval_cell(eps, metric, s) for s in scopes) + " |"
            for m, eps in episodes.items()
        ],
        "",
    ]
    if not found:
        return lines
    lines += [
        f"#### {TITLES[metric]}: pairs",
        "",
        "| A - B | scenario | scenes | objects | A | B | difference [95 %] | A only / B only "
        "| McNemar p | Holm p | decision | detectable |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for c in found:
        lines.append(
            f"| {c.a} - {c.b} | {c.scope} | {c.scenes} | {c.objects} | {c.rate_a:.2f} | {c.rate_b:.2f} "
            f"| {c.difference:+.2f} {interval(c.low, c.high)} | {c.a_only} / {c.b_only} | {c.p:.3g} "
            f"| {c.p_holm:.3g} | {c.decision()} | {size(c.detectable)} |"
        )
    return lines + [""]
