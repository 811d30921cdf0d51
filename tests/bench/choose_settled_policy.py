"""Run by hand on idle cores (python tests/bench/choose_settled_policy.py ROUND, ~30 min on 2 cores a round):
does the comparison's policy do work whose result is already settled? Candidates that skip some of it, against
today's `small-dgrasp-1v-pruned`, with the pool readout of docs/results/small/comparison.

Round 1 (docs/results/scale/settled-policy.json):
- `quarter`: after every 4th step only the best quarter of the candidates goes on (today: half);
- `early`: the best half goes on after every 2nd step (today: every 4th). Chosen: `small-dgrasp-1v-early`.

Round 2 (docs/results/scale/settled-policy-2.json), both of round 1's passing at once and pruning still earlier:
- `early-quarter`: the best quarter goes on after every 2nd step;
- `every-step`: the best half goes on after every step.

Round 3 (docs/results/scale/settled-policy-3.json): round 2's `every-step`, chosen for the least work, lost on
its second look (-0.09 [-0.17, +0.00]) and did not ship; `early-quarter`, which passed on the same tuning scenes
(round 2's outcomes, reused), is checked alone on a look of its own. On 20 scenes no object's outcome differed (43 objects,
0 and 0 discordant), and 43 objects cannot bound a loss inside 0.05 (the interval for no discordant pair is
[-0.067, +0.067]): undecided, not a loss. The check was then grown once to 40 scenes of the same look, a second
stage decided after seeing the first (said here and in the JSON). Three checks on fresh scenes have now been made
for this one question, one of them in two stages, each at the 90 % level: weigh a pass accordingly.

Today's pruning already makes the late steps cheap (16 candidates from step 20 on), so fewer steps
would save little: the first segment of 512 candidates is half of a plan's candidate-steps. Chosen
on 20 prism-simple scenes of the tuning stream (seed 1000): the candidate with the fewest
candidate-steps per plan (the work, counted from the policy's own segments; wall seconds are
reported beside it) whose paired difference in strict success against today's (90 %
cluster-bootstrap interval, shared/evaluation/paired.py) has its lower end above -0.05; then
checked on 20 fresh scenes of a look at the tuning stream that no earlier round used (round 1: 2000, round 2:
6000). The chosen candidate ships as its own policy file only where both tests pass. Every round keeps its
evaluations' per-object outcomes (docs/results/scale/settled-policy{,-2,-3}/; round 1's were not kept when it
ran) and skips those already there, so an interrupted round resumes."""

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from shared.base.host_memory import keep_freed_memory  # noqa: E402

keep_freed_memory()
import numpy as np  # noqa: E402

from shared.config.policy import load_policy_config  # noqa: E402
from shared.config.presets import get_preset  # noqa: E402
from shared.evaluation import paired, seed_streams  # noqa: E402
from shared.evaluation.episode import evaluate_scenarios  # noqa: E402
from shared.evaluation.journal import MemoryJournal  # noqa: E402
from shared.evaluation.model_planner import model_planner_factory  # noqa: E402
from shared.evaluation.outcomes import load_episodes, save_evaluation  # noqa: E402
from shared.grasp.model import load_grasp_model  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "docs/results/small/comparison/grasp/pool/model.safetensors"
SCENES, MARGIN = 20, 0.05
WORKERS = int(os.environ.get("SETTLED_WORKERS", "2"))  # 1 beside a long run on the other core
p = get_preset("small")
today = load_policy_config("small-dgrasp-1v-pruned", p.policy)
ROUNDS = {
    "1": ({"quarter": {"prune_keep": 0.25}, "early": {"prune_every": 2}}, seed_streams.TUNING_SECOND, ""),
    "2": (
        {"early-quarter": {"prune_every": 2, "prune_keep": 0.25}, "every-step": {"prune_every": 1}},
        seed_streams.TUNING_THIRD,
        "-2",
    ),
    "3": ({"early-quarter": {"prune_every": 2, "prune_keep": 0.25}}, seed_streams.TUNING_FOURTH, "-3"),
}
ROUND = sys.argv[1] if len(sys.argv) > 1 else "1"
if ROUND not in ROUNDS:
    sys.exit(f"choose_settled_policy: unknown round {ROUND!r} (known: {', '.join(ROUNDS)})")
CHANGES, LOOK, SUFFIX = ROUNDS[ROUND]
# Round 3 only: an undecided check (its interval holds both 0 and -MARGIN) grows once to twice its scenes. Decided
# AFTER round 3's 20-scene check came out undecided (see the docstring), so it is a second stage chosen on seeing
# the first, not a design fixed in advance.
EXTEND = ROUND == "3"
CANDIDATES = {"today": today, **{n: dataclasses.replace(today, **c) for n, c in CHANGES.items()}}


def candidate_steps(cfg) -> int:
    """Candidates times the steps each runs, over one plan (the policy's own segments and survivors)."""
    import math

    from shared.grasp.policy import segments

    n, total = cfg.candidates, 0
    for steps in segments(cfg):
        total += n * steps
        n = min(n, max(cfg.prune_min, math.ceil(cfg.prune_keep * n)))
    return total


work = REPO / f"docs/results/scale/settled-policy{SUFFIX}"
work.mkdir(parents=True, exist_ok=True)


def play(name: str, stream: int, scenes: int = SCENES) -> dict:
    """`name`'s evaluation of `scenes` scenes of `stream`; more scenes than SCENES play only the new ones (scene i
    depends on the stream and i alone), the wall seconds of both runs added."""
    tag = f"{name}-{stream}" + (f"-{scenes}" if scenes != SCENES else "")
    out, timing = work / f"{tag}.json", work / f"{tag}.seconds"
    if not (out.exists() and timing.exists()):
        journal, before = MemoryJournal(), 0.0
        if scenes > SCENES:
            first = play(name, stream)
            for outcome in load_episodes(first["file"]):
                journal.add(outcome)
            before = first["seconds"]
        model, _ = load_grasp_model(MODEL)
        t = time.perf_counter()
        r = evaluate_scenarios(["prism-simple"], scenes, 1, model_planner_factory(model, CANDIDATES[name]), stream,
                               width=p.render.width, height=p.render.height, progress=False, workers=WORKERS,
                               journal=journal)  # fmt: skip
        save_evaluation(out, r)
        timing.write_text(f"{before + time.perf_counter() - t:.1f}\n")
    seconds = float(timing.read_text())
    r = json.loads(out.read_text())
    attempts = sum(len(o.attempts) for o in load_episodes(out))
    print(name, stream, f"{seconds:.0f} s", attempts, "attempts", r["mean"]["strict_success"]["mean"], flush=True)
    return {"seconds": seconds, "attempts": attempts, "file": out}


def against_today(runs: dict, name: str) -> dict:
    pairs = paired.match(load_episodes(runs[name]["file"]), load_episodes(runs["today"]["file"]), "strict_success")
    c = paired.compare(name, "today", pairs, "strict_success", "prism-simple")
    return {"difference": c.difference, "low90": c.low90, "high90": c.high90, "objects": c.objects,
            "only_candidate": c.a_only, "only_today": c.b_only, "p": c.p,
            "candidate_steps": candidate_steps(CANDIDATES[name]), "candidate_steps_today": candidate_steps(today),
            "seconds_per_attempt": runs[name]["seconds"] / max(1, runs[name]["attempts"]),
            "seconds_per_attempt_today": runs["today"]["seconds"] / max(1, runs["today"]["attempts"])}  # fmt: skip


tuning = {name: play(name, seed_streams.TUNING) for name in CANDIDATES}
chosen_on = {name: against_today(tuning, name) for name in CANDIDATES if name != "today"}
passing = [n for n, c in chosen_on.items() if c["low90"] is not None and c["low90"] > -MARGIN]
chosen = min(passing, key=lambda n: chosen_on[n]["candidate_steps"]) if passing else None
check = None
if chosen is not None:
    second = {name: play(name, LOOK) for name in ("today", chosen)}
    check = against_today(second, chosen)
    if EXTEND and check["low90"] <= -MARGIN < 0 <= check["high90"]:  # undecided: neither within the margin nor a loss
        first_check = check
        second = {name: play(name, LOOK, 2 * SCENES) for name in ("today", chosen)}
        check = {**against_today(second, chosen), "scenes": 2 * SCENES, "first_stage": first_check}
summary = {
    "what": "policy work that can be skipped: candidates against small-dgrasp-1v-pruned (paired strict success, "
    "90 % cluster-bootstrap interval), pool readout of docs/results/small/comparison, prism-simple",
    "round": ROUND,
    "scenes": SCENES,
    "margin": MARGIN,
    "candidates": {n: dataclasses.asdict(c) for n, c in CANDIDATES.items()},
    "tuning": {"scene_seed": seed_streams.TUNING, "against_today": chosen_on},
    "chosen": chosen,
    "second_look": None if check is None else {"scene_seed": LOOK, "against_today": check},
    "ships": chosen is not None and check is not None and check["low90"] is not None and check["low90"] > -MARGIN,
}
out = REPO / f"docs/results/scale/settled-policy{SUFFIX}.json"
out.write_text(json.dumps(summary, indent=1, default=lambda x: x.item() if isinstance(x, np.generic) else str(x)))
print(json.dumps({k: v for k, v in summary.items() if k != "candidates"}, indent=1, default=str))
