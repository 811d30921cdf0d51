"""The convergence study's backbones: each budget's, from a segment of its trunk and a branch
(`shared.studies.budgets`), or the comparison's own where the budget is the comparison's.

A trunk segment trains the trunk of (backbone, seed) on to the budget's branch round and names the
checkpoint there in its result (so `shared.studies.repository_run.CommitLoop` keeps it); the
budget's backbone branches from that checkpoint and trains the budget's last rounds with its drop.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.nerf.schedule import EpochSchedule
from shared.studies.budgets import (
    branch_federated_run,
    branch_local_run,
    branch_round,
    extend_federated_run,
    extend_local_run,
)
from shared.studies.convergence import Convergence, Point


def reused(c: Convergence, p: Point) -> dict[str, Any] | None:
    """The comparison's backbone and readout where the point is the comparison's own model (seed 0,
    the comparison's round count, the comparison's data); None elsewhere."""
    if c.comparison is None or p.seed != 0 or p.budget != c.reference:
        return None
    described = Path(c.comparison) / "backbones" / f"{p.backbone}.json"
    readout = Path(c.comparison) / "grasp" / p.backbone / "model.safetensors"
    if not described.is_file() or not readout.is_file():
        raise UserError(
            f"--data-from {c.comparison}: its {p.backbone} backbone or readout is not trained yet; the "
            f"{p.budget}-round budget reuses them (finish the comparison first)"
        )
    return {"backbone": json.loads(described.read_text()), "readout": str(readout)}


def steps_per_round(c: Convergence, name: str, manifest: dict) -> list[int]:
    """Each site's training steps per round (pool: per epoch): pool and pool-fed sites hold all four
    scenarios, fed sites one each."""
    from shared.nerf.data import ViewSampleDataset
    from shared.nerf.train import epoch_steps

    sites = [Path(manifest["sites"][s]) for s in SCENARIOS]
    groups = [[p] for p in sites] if name == "fed" else [sites]
    cfg = c.setup.preset.nerf_train
    return [epoch_steps(ViewSampleDataset(g, num_sources=c.views, seed=0), cfg) for g in groups]


def branch_point(c: Convergence, p: Point, manifest: dict) -> int:
    """The round the budget branches from its trunk at (`budgets.branch_round`, at every site)."""
    return branch_round(p.budget, c.reference, steps_per_round(c, p.backbone, manifest), c.setup.preset.nerf_train)


def trunk_stage(c: Convergence, p: Point, manifest: dict) -> int:
    """The trunk segment the budget branches from, as a stage of its own (none for a reused model, or
    a budget that branches at round 0); returns the branch round."""
    at = branch_point(c, p, manifest)
    if at > 0:
        c.stage(
            f"{p.backbone}-s{p.seed}: trunk to round {at}",
            c.path("trunks", f"{p.backbone}-s{p.seed}-r{at:04d}.json"),
            lambda: trunk_segment(c, p, manifest, at),
        )
    return at


def budget_backbone(c: Convergence, p: Point, manifest: dict, reuse: dict | None, at: int) -> dict:
    """The backbone of the budget: the comparison's (`reuse`), or the branch of its trunk at round
    `at`, trained to the end."""
    out = c.path("backbones", f"{p.tag}.json")
    if reuse is not None:
        result = {**reuse["backbone"], "budget": p.budget, "seed": p.seed, "reused_from": str(c.comparison)}
        atomic_write_json(out, result)
        return result
    trunk, branch = _run(c, p, "trunk"), _run(c, p, f"b{p.budget:04d}")
    schedule = EpochSchedule(c.reference, p.budget)
    if p.backbone == "pool":
        if at > 0:
            branch_local_run(trunk, branch, at, p.budget, c.reference)
        final = _local(c, p, manifest, branch, p.budget, schedule)
    else:
        if at > 0:
            branch_federated_run(trunk, branch, at, p.budget)
        final = _federated(c, p, manifest, branch, p.budget, (c.reference, p.budget))
    result = {"checkpoint": str(final), "kind": p.backbone, "views": c.views, "seed": p.seed, "budget": p.budget}
    result |= {"branched_at": at, "warmup_rounds": c.reference}
    atomic_write_json(out, result)
    return result


def trunk_segment(c: Convergence, p: Point, manifest: dict, at: int) -> dict:
    """The trunk of (backbone, seed) trained on to round `at`; its checkpoint there."""
    trunk = _run(c, p, "trunk")
    if p.backbone == "pool":
        if (trunk / "config.json").exists():
            extend_local_run(trunk, at)
        _local(c, p, manifest, trunk, at, EpochSchedule(c.reference, None))
        per_epoch = int(json.loads((trunk / "config.json").read_text())["steps_per_epoch"])
        checkpoint = trunk / "checkpoints" / f"step-{at * per_epoch:07d}.safetensors"
    else:
        if (trunk / "federation.json").exists():
            extend_federated_run(trunk, at)
        checkpoint = _federated(c, p, manifest, trunk, at, (c.reference, -1))
    result = {"checkpoint": str(checkpoint), "round": at, "kind": p.backbone, "seed": p.seed}
    atomic_write_json(c.path("trunks", f"{p.backbone}-s{p.seed}-r{at:04d}.json"), result)
    return result


def _run(c: Convergence, p: Point, which: str) -> Path:
    return c.path("runs", f"{p.backbone}-s{p.seed}", which)


def _local(c: Convergence, p: Point, manifest: dict, run: Path, epochs: int, schedule: EpochSchedule) -> Path:
    from shared.nerf.backbone_run import train_run

    run.mkdir(parents=True, exist_ok=True)
    return train_run(
        [Path(manifest["sites"][s]) for s in SCENARIOS],
        c.views,
        c.setup.preset,
        run,
        epochs=epochs,
        resume=(run / "config.json").exists(),
        seed=p.seed,
        vit_weights=c.setup.vit_weights,
        epoch_checkpoints=True,
        schedule=schedule,
    )


def _federated(c: Convergence, p: Point, manifest: dict, run: Path, rounds: int, schedule: tuple[int, int]) -> Path:
    from shared.studies.comparison.compare import FEDERATIONS
    from shared.studies.comparison.federation_processes import run_federation

    sites_dir = Path(next(iter(manifest["sites"].values()))).parent
    run.parent.mkdir(parents=True, exist_ok=True)
    log = run.parent / f"{run.name}.log"
    sites = FEDERATIONS[p.backbone]
    return run_federation(
        c.setup, p.backbone, sites, c.views, sites_dir, run, log, rounds=rounds, seed=p.seed, schedule=schedule
    )
