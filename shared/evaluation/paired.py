"""Paired comparison of two grasp evaluations on the same scenes and planner seeds.

Two models evaluated on the same test scenes (same scene seeds) with the same planner seeds give
one pair of outcomes per object: (scenario, scene, repeat, object) lifted by A, by B. From these:

- the difference in a success rate (A - B, objects pooled) with a 95 % interval from a cluster
  bootstrap over scenes: the objects of one scene (all repeats) are resampled together, because
  they share a layout and so their outcomes move together (`scipy.stats.bootstrap`, percentile
  method, on per-scene sums; the statistic is the ratio of summed differences to summed objects);
- an exact McNemar test on the discordant objects (A lifted and B not, or the reverse): under
  "no difference" each discordant object goes either way with probability 1/2
  (`scipy.stats.binomtest`). It treats objects as independent, which the bootstrap does not;
- Holm's step-down correction across the pairs of one table (`holm`);
- the decision, one of three: *distinguishable* when the Holm-adjusted p is below alpha *and* the
  95 % interval excludes 0; *equivalent within +-MARGIN* when two one-sided tests at alpha reject
  both |difference| >= MARGIN, i.e. the 90 % bootstrap interval lies inside (-MARGIN, MARGIN);
  else *undecided*;
- the smallest difference this evaluation detects at power 0.8 (`smallest_detectable`): exact, from
  the conditional binomial of exact McNemar (discordant pairs ~ Binomial(n, disagreement), A's share
  of them ~ Binomial(D, (1 + difference / disagreement) / 2)), at Holm's strictest level, on the
  effective number of independent pairs (objects / the design effect the bootstrap measured). The
  normal approximation (Connor 1987) overstates McNemar's power at these sizes: 0.76-0.78 where
  it claims 0.80 (`tests/test_paired.py` checks the exact power against simulated draws).

`pairs_needed` sizes an evaluation the same way: the fewest paired objects whose exact power
reaches 0.8 at a given disagreement rate, times the design effect of clustering.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from shared.evaluation.outcomes import EpisodeOutcome

METRICS = ("strict_success", "lifted_with_recovery")
ALPHA, POWER, LEVEL = 0.05, 0.8, 0.95
MARGIN = 0.10  # the equivalence margin: differences smaller than this are what "as good as" means here
RESAMPLES = 4999
ObjectKey = tuple[str, str, int, int, int, int]  # (scenario, seed stream, scene seed, scene, repeat, object)


def object_outcomes(episodes: Sequence[EpisodeOutcome], metric: str) -> dict[ObjectKey, tuple[bool, int, str]]:
    """Per object: whether it counts under `metric` (METRICS), its episode's planner seed, its label."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; valid: {', '.join(METRICS)}")
    out: dict[ObjectKey, tuple[bool, int, str]] = {}
    for e in episodes:
        n = len(e.objects)
        for o in e.objects:
            hit = o.strict(n) if metric == "strict_success" else o.with_recovery(n)
            key = (e.scenario, e.seed_stream, e.scene_seed, e.scene_index, e.repeat, o.index)
            out[key] = (hit, e.planner_seed, o.label)
    return out


@dataclass(frozen=True)
class Pairs:
    """Matched outcomes of A and B: one row per object, and the scene (cluster) each belongs to."""

    a: np.ndarray  # (N,) bool
    b: np.ndarray  # (N,) bool
    cluster: np.ndarray  # (N,) int, 0..scenes-1

    @property
    def scenes(self) -> int:
        return int(self.cluster.max()) + 1 if self.cluster.size else 0


def match(a: Sequence[EpisodeOutcome], b: Sequence[EpisodeOutcome], metric: str, scenario: str | None = None) -> Pairs:
    """The objects both evaluations played in the same scene (scenario, seed stream, scene seed and
    index), with the same planner seed (of `scenario`, or all). Objects whose labels differ there
    are not the same objects (another YCB library, say): a ValueError, not a silent pairing."""
    oa, ob = object_outcomes(a, metric), object_outcomes(b, metric)
    keys = sorted(k for k in oa.keys() & ob.keys() if oa[k][1] == ob[k][1] and scenario in (None, k[0]))
    differ = [k for k in keys if oa[k][2] != ob[k][2]]
    if differ:
        raise ValueError(f"{len(differ)} objects differ between the two evaluations' scenes, e.g. {differ[0]}")
    scenes: dict[tuple, int] = {}
    cluster = [scenes.setdefault(k[:4], len(scenes)) for k in keys]
    return Pairs(
        np.array([oa[k][0] for k in keys], dtype=bool),
        np.array([ob[k][0] for k in keys], dtype=bool),
        np.array(cluster, dtype=np.int64),
    )


@dataclass(frozen=True)
class Comparison:
    a: str
    b: str
    scope: str  # a scenario, or "all"
    metric: str
    scenes: int
    objects: int  # matched object outcomes (all repeats)
    rate_a: float
    rate_b: float
    difference: float  # rate_a - rate_b
    low: float  # 95 % cluster-bootstrap interval of the difference
    high: float
    standard_error: float  # the bootstrap's
    a_only: int  # discordant: A lifted, B did not
    b_only: int
    p: float  # exact McNemar, two-sided
    low90: float = float("nan")  # 90 % interval (the two one-sided tests of equivalence at ALPHA)
    high90: float = float("nan")
    p_holm: float = float("nan")
    detectable: float = float("nan")  # smallest detectable |difference| at POWER (nan: none this size can detect)

    @property
    def disagreement(self) -> float:
        return (self.a_only + self.b_only) / self.objects if self.objects else 0.0

    @property
    def distinguishable(self) -> bool:
        return bool(self.p_holm < ALPHA and (self.low > 0 or self.high < 0))

    @property
    def equivalent(self) -> bool:
        """Both one-sided tests reject a difference of MARGIN or more (the 90 % interval inside +-MARGIN)."""
        return bool(self.low90 > -MARGIN and self.high90 < MARGIN)

    def decision(self) -> str:
        if self.distinguishable:
            return "distinguishable"
        return f"equivalent within ±{MARGIN:.2f}" if self.equivalent else "undecided"


def difference_interval(pairs: Pairs, rng: np.random.Generator) -> tuple[float, float, float]:
    """The cluster-bootstrap 95 % interval (percentile) and standard error of rate(A) - rate(B)."""
    low, high, se, _, _ = difference_intervals(pairs, rng)
    return low, high, se


def difference_intervals(pairs: Pairs, rng: np.random.Generator) -> tuple[float, float, float, float, float]:
    """(95 % low, high, standard error, 90 % low, high) of rate(A) - rate(B) from one cluster bootstrap
    (percentile). One scene leaves nothing to resample: all nan. Scenes that all give the same value
    make the bootstrap a point mass: (value, value, 0, value, value), whose zero error sizes nothing."""
    d = np.bincount(pairs.cluster, weights=pairs.a.astype(float) - pairs.b.astype(float))
    n = np.bincount(pairs.cluster).astype(float)
    if len(d) < 2:
        return math.nan, math.nan, math.nan, math.nan, math.nan
    if np.allclose(d / n, d[0] / n[0]):
        value = float(d.sum() / n.sum())
        return value, value, 0.0, value, value

    def ratio(ds: np.ndarray, ns: np.ndarray, axis: int = -1) -> np.ndarray:
        return ds.sum(axis=axis) / ns.sum(axis=axis)

    res = stats.bootstrap(
        (d, n),
        ratio,
        paired=True,
        vectorized=True,
        n_resamples=RESAMPLES,
        confidence_level=LEVEL,
        method="percentile",
        rng=rng,
    )
    tail = 100 * (1 - 0.90) / 2  # the same resamples give the 90 % interval of the equivalence tests
    low90, high90 = np.percentile(res.bootstrap_distribution, [tail, 100 - tail])
    ci = res.confidence_interval
    return float(ci.low), float(ci.high), float(res.standard_error), float(low90), float(high90)


def rate_interval(pairs: Pairs, rng: np.random.Generator) -> tuple[float, float]:
    """The 95 % interval of A's rate alone: a cluster bootstrap over scenes; when every object has
    the same outcome (a rate of 0 or 1, where resampling has nothing to vary) the exact
    Clopper-Pearson interval of that many objects instead of [0, 0] or [1, 1]."""
    n = int(pairs.a.size)
    if n and (pairs.a.all() or not pairs.a.any()):
        ci = stats.binomtest(int(pairs.a.sum()), n).proportion_ci(confidence_level=LEVEL, method="exact")
        return float(ci.low), float(ci.high)
    low, high, _ = difference_interval(Pairs(pairs.a, np.zeros_like(pairs.a), pairs.cluster), rng)
    return low, high


def discordance_bounds(discordant: int, objects: int) -> tuple[float, float]:
    """(-u, u): |rate(A) - rate(B)| is at most the fraction of objects on which they disagree, and u
    is that fraction's exact upper bound at one-sided 95 % (Clopper-Pearson): the equivalence tests'
    interval where the bootstrap has nothing to resample (0 of 11 discordant: +-0.24; 0 of 300: +-0.01)."""
    ci = stats.binomtest(discordant, objects).proportion_ci(confidence_level=1 - 2 * ALPHA, method="exact")
    return -float(ci.high), float(ci.high)


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p: the discordant objects as a Binomial(a_only + b_only, 1/2)."""
    total = a_only + b_only
    return 1.0 if total == 0 else float(stats.binomtest(a_only, total, 0.5).pvalue)


def compare(a_label: str, b_label: str, pairs: Pairs, metric: str, scope: str, seed: int = 0) -> Comparison:
    """The paired comparison of one pair on `pairs` (Holm's p and the detectable size come from `correct`)."""
    if pairs.a.size == 0:
        raise ValueError(f"{a_label} and {b_label} share no objects with the same planner seed in {scope}")
    low, high, se, low90, high90 = difference_intervals(pairs, np.random.default_rng(seed))
    a_only = int(np.sum(pairs.a & ~pairs.b))
    b_only = int(np.sum(~pairs.a & pairs.b))
    if low90 == high90:  # a point mass (every scene the same difference): it would call 11 objects "equivalent"
        low90, high90 = discordance_bounds(a_only + b_only, int(pairs.a.size))
    return Comparison(
        a_label,
        b_label,
        scope,
        metric,
        pairs.scenes,
        int(pairs.a.size),
        float(pairs.a.mean()),
        float(pairs.b.mean()),
        float(pairs.a.mean() - pairs.b.mean()),
        low,
        high,
        se,
        a_only,
        b_only,
        mcnemar_exact(a_only, b_only),
        low90,
        high90,
    )


def holm(p: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (monotone, capped at 1), in the order given."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    adjusted, running = [0.0] * len(p), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        adjusted[i] = running
    return adjusted


def correct(comparisons: Sequence[Comparison]) -> list[Comparison]:
    """The comparisons of one family with Holm's p and the smallest detectable difference filled in
    (exact power at Holm's strictest level, ALPHA / m, on the effective number of pairs)."""
    from dataclasses import replace

    m = max(1, len(comparisons))
    adjusted = holm([c.p for c in comparisons])
    out = []
    for c, q in zip(comparisons, adjusted):
        detectable = math.nan
        if c.standard_error > 0 and c.disagreement > 0:
            effective = int(c.objects / max(1.0, design_effect(c)))
            detectable = smallest_detectable(effective, c.disagreement, ALPHA / m)
        out.append(replace(c, p_holm=q, detectable=detectable))
    return out


def _rejection_bounds(discordant: np.ndarray, alpha: float) -> np.ndarray:
    """Per discordant count D, the largest c such that exact two-sided McNemar rejects when the smaller
    side has at most c objects (-1: it never rejects): 2 P(Binomial(D, 1/2) <= c) <= alpha."""
    out = np.full(discordant.shape, -1, dtype=np.int64)
    for i, d in enumerate(discordant):
        if d == 0:
            continue
        cdf = stats.binom.cdf(np.arange(d // 2 + 1), d, 0.5)
        ok = np.nonzero(np.minimum(1.0, 2 * cdf) <= alpha)[0]
        out[i] = ok[-1] if ok.size else -1
    return out


def exact_power(pairs: int, disagreement: float, difference: float, alpha: float = ALPHA) -> float:
    """The probability that exact McNemar at `alpha` rejects "no difference" on `pairs` independent
    paired objects when the models disagree on a fraction `disagreement` and differ by `difference`:
    D ~ Binomial(pairs, disagreement) discordant objects, A lifted k ~ Binomial(D, q) of them,
    q = (1 + difference / disagreement) / 2."""
    psi, delta = disagreement, abs(difference)
    if not 0 <= delta <= psi <= 1:
        raise ValueError(f"need 0 <= |difference| <= disagreement <= 1, got {difference} and {disagreement}")
    if pairs < 1 or psi == 0:
        return 0.0
    d = np.arange(pairs + 1)
    weight = stats.binom.pmf(d, pairs, psi)
    c = _rejection_bounds(d, alpha)
    q = (1 + delta / psi) / 2
    reject = np.where(c >= 0, stats.binom.cdf(c, d, q) + stats.binom.sf(d - c - 1, d, q), 0.0)
    return float(np.sum(weight * reject))


def smallest_detectable(pairs: int, disagreement: float, alpha: float = ALPHA, power: float = POWER) -> float:
    """The smallest |difference| that `pairs` independent paired objects detect with `power` (nan when
    even a difference as large as the disagreement is not)."""
    psi = disagreement
    if pairs < 1 or psi <= 0 or exact_power(pairs, psi, psi, alpha) < power:
        return math.nan
    low, high = 0.0, psi
    for _ in range(30):
        mid = (low + high) / 2
        low, high = (mid, high) if exact_power(pairs, psi, mid, alpha) < power else (low, mid)
    return high


def pairs_needed(
    difference: float, disagreement: float, design_effect: float = 1.0, alpha: float = ALPHA, power: float = POWER
) -> int:
    """Paired objects needed to detect `difference` (two-sided `alpha`, `power`, exact McNemar) when
    the two models disagree on a fraction `disagreement` of objects, times `design_effect` (the
    variance of the clustered estimate over that of independent pairs). Exact power is not monotone
    in n (McNemar is discrete): this is the smallest n from which it stays at `power` for the next 20."""
    delta, psi = abs(difference), disagreement
    if not 0 < delta < psi <= 1:
        raise ValueError(f"need 0 < |difference| < disagreement <= 1, got {difference} and {disagreement}")
    high = 8
    while exact_power(high, psi, delta, alpha) < power:
        high *= 2
    low = high // 2
    while low + 1 < high:  # the first n at power, then step past the saw-tooth dips
        mid = (low + high) // 2
        low, high = (mid, high) if exact_power(mid, psi, delta, alpha) < power else (low, mid)
    n = high
    while any(exact_power(n + k, psi, delta, alpha) < power for k in range(1, 21)):
        n += 1
    return math.ceil(n * max(1.0, design_effect))


def design_effect(c: Comparison) -> float:
    """The bootstrap variance of the difference over the variance if objects were independent pairs."""
    if c.objects == 0:
        return 1.0
    psi, delta = c.disagreement, c.difference
    independent = (psi - delta**2) / c.objects
    return float(c.standard_error**2 / independent) if independent > 0 else 1.0
