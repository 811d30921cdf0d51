"""Scoring of simulated grasping episodes (thesis 3.3.3, 4.3, 5.x; Breyer et al. 2020).

An episode is one scene with n objects. The policy plans on the current views, the grasp is
executed, a lifted object is removed and the views are re-rendered; this is repeated up to 2n
times and stops early once the scene is empty. From the recorded sequence of attempts (each
`Attempt(lifted, object_index)`) three rates are counted:

- Strict success rate (thesis 3.3.3: "the same number of trials as objects are allowed, a
  trial counts as success if the object is lifted"; 4.3: "one attempt per object"):
  objects lifted within the first n attempts / n.
- Object-lifted rate with recovery (thesis 3.3.3: "up to twice as many attempts as objects
  are allowed, the metric reports the fraction of objects eventually lifted"; 4.3: "up to two
  attempts per object"): objects lifted within the first 2n attempts / n.
- Percent cleared (VGN, Breyer et al. 2020, "clutter removal"): that episode ends after two
  consecutive failed attempts or when the scene is empty; percent cleared = objects removed /
  objects. It is computed from the same sequence by applying VGN's stopping rule to it: the
  scene evolves identically up to that point, so the prefix is exactly VGN's episode. Under
  VGN's rule an episode never needs more than 2n attempts (2n attempts without two failures
  in a row contain at least n successes), so the 2n-attempt recording always contains it.

Over a scenario, each repeat's rate is pooled over its scenes (objects lifted summed over
scenes / objects summed over scenes); the reported mean and standard deviation (population,
0 for one repeat) are over repeats (thesis: repeated runs with different seeds, mean +- 1 sigma).
The mean over scenarios is the unweighted mean of the scenario means (the thesis tables'
"mean" column).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

METRICS = ("strict_success", "lifted_with_recovery", "percent_cleared")


@dataclass(frozen=True)
class Attempt:
    """One grasp attempt: whether an object was lifted, and which (None when unknown or none)."""

    lifted: bool
    object_index: int | None = None


@dataclass(frozen=True)
class EpisodeScore:
    objects: int  # n, objects in the scene at the start
    attempts: int  # attempts recorded (<= 2n)
    lifted_strict: int  # objects lifted within the first n attempts
    lifted_with_recovery: int  # objects lifted within the first 2n attempts
    cleared_vgn: int  # objects removed before VGN's stopping rule ends the episode
    attempts_vgn: int  # attempts VGN's episode takes

    def count(self, metric: str) -> int:
        """Objects counted by `metric` (one of METRICS)."""
        return {
            "strict_success": self.lifted_strict,
            "lifted_with_recovery": self.lifted_with_recovery,
            "percent_cleared": self.cleared_vgn,
        }[metric]

    def rate(self, metric: str) -> float:
        return self.count(metric) / self.objects


def _validate(outcomes: Sequence[Attempt], objects: int) -> None:
    if isinstance(objects, bool) or not isinstance(objects, int) or objects < 1:
        raise ValueError(f"a scene needs at least one object, got {objects!r}")
    if len(outcomes) > 2 * objects:
        raise ValueError(f"{len(outcomes)} attempts recorded for {objects} objects; at most {2 * objects} are run")
    lifted_so_far: set[int] = set()
    count = 0
    for i, a in enumerate(outcomes):
        if count == objects:
            raise ValueError(f"attempt {i} was recorded after the scene was empty")
        if a.object_index is not None and not 0 <= a.object_index < objects:
            raise ValueError(f"attempt {i}: object index {a.object_index} outside 0..{objects - 1}")
        if a.lifted:
            if a.object_index is not None:
                if a.object_index in lifted_so_far:
                    raise ValueError(f"attempt {i}: object {a.object_index} was already lifted and removed")
                lifted_so_far.add(a.object_index)
            count += 1


def _vgn_prefix(outcomes: Sequence[Attempt], objects: int) -> tuple[int, int]:
    """(objects removed, attempts) of VGN's episode: stop after two failures in a row or when empty."""
    removed = failures_in_a_row = attempts = 0
    for a in outcomes:
        if removed == objects or failures_in_a_row == 2:
            break
        attempts += 1
        if a.lifted:
            removed += 1
            failures_in_a_row = 0
        else:
            failures_in_a_row += 1
    return removed, attempts


def score_episode(outcomes: Sequence[Attempt], objects: int) -> EpisodeScore:
    """Score one episode of a scene with `objects` objects from its recorded attempts (in order)."""
    outcomes = list(outcomes)
    _validate(outcomes, objects)
    cleared, attempts_vgn = _vgn_prefix(outcomes, objects)
    return EpisodeScore(
        objects=objects,
        attempts=len(outcomes),
        lifted_strict=sum(a.lifted for a in outcomes[:objects]),
        lifted_with_recovery=sum(a.lifted for a in outcomes[: 2 * objects]),
        cleared_vgn=cleared,
        attempts_vgn=attempts_vgn,
    )


def _mean_std(values: Sequence[float]) -> dict[str, float]:
    mean = sum(values) / len(values)
    return {"mean": mean, "std": math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))}


def aggregate(scores_per_repeat: Sequence[Sequence[EpisodeScore]]) -> dict[str, Any]:
    """Rates of one scenario over repeats: each repeat pooled over its scenes, then mean and
    population std over repeats. Each metric also lists its per-repeat rates ("per_repeat");
    "objects" and "attempts" are totals over all repeats and scenes."""
    if not scores_per_repeat or any(not repeat for repeat in scores_per_repeat):
        raise ValueError("aggregate needs at least one repeat, each with at least one scored episode")
    result: dict[str, Any] = {}
    for metric in METRICS:
        per_repeat = [
            sum(s.count(metric) for s in repeat) / sum(s.objects for s in repeat) for repeat in scores_per_repeat
        ]
        result[metric] = {**_mean_std(per_repeat), "per_repeat": per_repeat}
    result["objects"] = sum(s.objects for repeat in scores_per_repeat for s in repeat)
    result["attempts"] = sum(s.attempts for repeat in scores_per_repeat for s in repeat)
    result["repeats"] = len(scores_per_repeat)
    result["episodes"] = sum(len(repeat) for repeat in scores_per_repeat)
    return result


def mean_over_scenarios(dicts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Combine `aggregate` results of several scenarios: mean = unweighted mean of the scenario
    means; when every scenario has the same number of repeats, std is the population std over
    repeats of the per-repeat scenario-averaged rate (repeat r of each scenario taken together),
    otherwise the mean of the scenario stds. Counts are summed."""
    dicts = list(dicts)
    if not dicts:
        raise ValueError("mean_over_scenarios needs at least one scenario result")
    result: dict[str, Any] = {}
    for metric in METRICS:
        mean = sum(d[metric]["mean"] for d in dicts) / len(dicts)
        repeats = {len(d[metric].get("per_repeat", ())) for d in dicts}
        if len(repeats) == 1 and 0 not in repeats:
            (r,) = repeats
            per_repeat = [sum(d[metric]["per_repeat"][i] for d in dicts) / len(dicts) for i in range(r)]
            result[metric] = {"mean": mean, "std": _mean_std(per_repeat)["std"], "per_repeat": per_repeat}
        else:
            result[metric] = {"mean": mean, "std": sum(d[metric]["std"] for d in dicts) / len(dicts)}
    for key in ("objects", "attempts", "episodes"):
        if all(key in d for d in dicts):
            result[key] = sum(d[key] for d in dicts)
    result["scenarios"] = len(dicts)
    return result
