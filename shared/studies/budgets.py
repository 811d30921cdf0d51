"""Budgets that are real runs, by branching: what a user with an R-round budget would get, for
several R, from one trunk per backbone instead of one whole run per budget.

The thesis's schedule drops the learning rates x finetune_factor at finetune_fraction of a run
(`shared.nerf.schedule`), so round 10 of a 40-round run is not the model a 10-round run ends
with: it never had the drop. A *trunk* runs the schedule without a drop (`EpochSchedule(W, None)`);
the budget of R rounds *branches* from the trunk at the last round boundary before its drop
(`branch_round`: 9 of 10, 18 of 20, 36 of 40) and runs the remaining rounds with
`EpochSchedule(W, R)`. Up to that boundary the branch's schedule is the trunk's step for step,
and every draw of a step depends only on the seed and the step (`shared.engine.training`), so the
branch equals a plain run of R rounds whose warm-up is that of W rounds. The warm-up is a
fraction of a run's length, so one trunk fixes it at one length, W: the comparison's round count,
whose branch is then the comparison's own model (`tests/test_budgets.py`: equal weights). A longer
budget's branch warms up over the same steps as W's run (0.02 x W rounds) instead of 0.02 x R
rounds: shorter than a plain R-round run's, and past after a fraction of the first round either way.

Local runs (pool) branch with their optimiser state (`branch_local_run`): the trunk keeps a
checkpoint at every epoch's end with the Adam moments beside it. A federation's sites start
their optimiser afresh every round (`shared.nerf.site_round`), so a federated branch needs only the
global weights of its branch round.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from shared.base.errors import UserError
from shared.base.files import atomic_write_json, atomic_write_text
from shared.config.nerf import TrainConfig
from shared.engine.rundir import truncate_metrics
from shared.nerf.schedule import EpochSchedule, Schedule


def branch_round(budget: int, warmup: int, steps_per_round: list[int], cfg: TrainConfig) -> int:
    """The last round boundary k <= `budget` before which the budget's schedule (`EpochSchedule(warmup,
    budget)`) and the trunk's (`EpochSchedule(warmup, None)`) agree on every step, at every site
    (`steps_per_round`: each site's steps per round; pool: one)."""
    if budget < 1 or not steps_per_round:
        raise UserError(f"a budget is a positive number of rounds with at least one site, got {budget}")
    for k in range(budget, -1, -1):
        if all(_agree(k * e, EpochSchedule(warmup, budget).in_steps(e), EpochSchedule(warmup, None).in_steps(e), cfg)
               for e in steps_per_round):  # fmt: skip
            return k
    return 0  # unreachable: at k = 0 no step is shared


def _agree(steps: int, a: Schedule, b: Schedule, cfg: TrainConfig) -> bool:
    """The two schedules give the same rate at steps 0..steps-1 (they differ only from a drop on,
    so the last shared step decides)."""
    return steps == 0 or a.factor(steps - 1, cfg) == b.factor(steps - 1, cfg)


def branch_local_run(trunk: Path, branch: Path, at_epoch: int, budget: int, warmup: int) -> Path:
    """A run directory for the budget of `budget` epochs that resumes from the trunk's checkpoint at
    the end of epoch `at_epoch` (weights and optimiser state) with `EpochSchedule(warmup, budget)`:
    `backbone_run.train_run(..., epochs=budget, resume=True, epoch_checkpoints=True, schedule=...)`
    then trains it to the end. An existing branch is left as it is (a resume goes on from its own
    newest checkpoint). Returns `branch`."""
    if (branch / "config.json").exists():
        return branch
    config = json.loads((trunk / "config.json").read_text())
    per_epoch = int(config["steps_per_epoch"])
    stem = f"step-{at_epoch * per_epoch:07d}"
    parts = sorted((trunk / "checkpoints").glob(f"{stem}.*"))  # weights, optimiser state, their sidecars
    if at_epoch > 0 and not {f"{stem}.json", f"{stem}.optimizer.json"} <= {p.name for p in parts}:
        raise UserError(f"the trunk {trunk} has no whole checkpoint of epoch {at_epoch} ({stem})")
    staging = branch.with_name(branch.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "checkpoints").mkdir(parents=True)
    for part in parts if at_epoch > 0 else []:
        shutil.copy2(part, staging / "checkpoints" / part.name)
    if (trunk / "metrics.jsonl").exists():
        shutil.copy2(trunk / "metrics.jsonl", staging / "metrics.jsonl")
        truncate_metrics(staging / "metrics.jsonl", at_epoch * per_epoch)
    schedule = EpochSchedule(warmup, budget).in_steps(per_epoch)
    branched = {"trunk": str(trunk), "at_epoch": at_epoch}
    atomic_write_json(
        staging / "config.json",
        {**config, "total_steps": budget * per_epoch, "schedule": schedule.to_dict(), "branched_from": branched},
    )
    staging.rename(branch)  # the branch appears whole or not at all
    return branch


def branch_federated_run(trunk: Path, branch: Path, at_round: int, budget: int) -> Path:
    """A server run directory for the budget of `budget` rounds that `server --resume` continues
    from the trunk's global weights of round `at_round`, with the drop where a `budget`-round run
    has it (the trunk's warm-up kept): its federation.json and rounds 0..at_round. An existing
    branch is left as it is. Returns `branch`."""
    from shared.federation.settings import RunSettings

    if (branch / "federation.json").exists():
        return branch
    settings = RunSettings.from_json((trunk / "federation.json").read_text())
    warmup = settings.warmup_rounds or settings.rounds
    rounds = [
        trunk / "rounds" / f"round-{r:04d}{suffix}" for r in range(at_round + 1) for suffix in (".safetensors", ".json")
    ]
    missing = [p for p in rounds if not p.exists()]
    if missing:
        raise UserError(f"the trunk {trunk} has no checkpoint of round {at_round} ({missing[0].name})")
    staging = branch.with_name(branch.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "rounds").mkdir(parents=True)
    for path in rounds:
        shutil.copy2(path, staging / "rounds" / path.name)
    if (trunk / "metrics.jsonl").exists():  # server --resume keeps the lines of the rounds it keeps
        shutil.copy2(trunk / "metrics.jsonl", staging / "metrics.jsonl")
    budget_settings = dataclasses.replace(settings, rounds=budget, warmup_rounds=warmup, decay_rounds=budget)
    atomic_write_text(staging / "federation.json", budget_settings.to_json())
    atomic_write_json(staging / "branched-from.json", {"trunk": str(trunk), "at_round": at_round})
    staging.rename(branch)
    return branch


def extend_local_run(run: Path, epochs: int) -> None:
    """Let a trunk (a local run without a drop, whose schedule does not depend on its length) go on
    to `epochs`: its config's length becomes that many epochs and its end model is set aside, so
    `train_run(..., epochs=epochs, resume=True)` continues from its newest checkpoint. A run already
    that long, or longer, is left as it is."""
    path = run / "config.json"
    config = json.loads(path.read_text())
    schedule = config.get("schedule") or {}
    if schedule.get("decay_total", 0) is not None:
        raise UserError(f"{run} is not a trunk (its schedule drops the rates), so it cannot be made longer")
    total = epochs * int(config["steps_per_epoch"])
    if total <= int(config["total_steps"]):
        return
    atomic_write_json(path, {**config, "total_steps": total})
    for end in (run / "model.safetensors", run / "model.json"):
        end.unlink(missing_ok=True)


def extend_federated_run(run: Path, rounds: int) -> None:
    """The same for a federated trunk (decay_rounds -1): federation.json's rounds become `rounds`,
    so `server --resume` goes on from the trunk's last round."""
    from shared.federation.settings import RunSettings

    path = run / "federation.json"
    settings = RunSettings.from_json(path.read_text())
    if settings.decay_rounds != -1:
        raise UserError(f"{run} is not a trunk (its schedule drops the rates), so it cannot be made longer")
    if rounds <= settings.rounds:
        return
    atomic_write_text(path, dataclasses.replace(settings, rounds=rounds).to_json())
    (run / "finished.json").unlink(missing_ok=True)
