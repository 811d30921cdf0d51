"""Bayesian tuning of the policy's inference settings (thesis 4.1.3, table 4.1).

optuna's Gaussian-process sampler searches steps 8-32, lr_t 0-0.4, decay_t 0-1, lr_r 0-1.57 and
decay_r 0-1; the objective is the strict success rate on held-out scenes, i.e. scenes recorded
in a dataset file (prism-simple in the thesis) and rebuilt object for object in simulation. The
number of candidates stays the preset's. Every trial plays the same scenes with the same seeds;
with `workers` > 1 a trial's episodes are dealt to forked processes (`shared.evaluation.workers`)
and their scores gathered in scene order, so every trial's value is that of one worker.
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from scenarios.renderer import Light
from scenarios.scenario import get_scenario, rebuild_scene
from scenarios.world import World
from scenarios.ycb import YcbLibrary
from shared.config.policy import PolicyConfig
from shared.dataset import DatasetReader
from shared.evaluation.episode import EpisodeScene, play_episode
from shared.evaluation.scoring import EpisodeScore, aggregate
from shared.geometry import CameraIntrinsics

SPACE = {"steps": (8, 32), "lr_t": (0.0, 0.4), "decay_t": (0.0, 1.0), "lr_r": (0.0, math.pi / 2), "decay_r": (0.0, 1.0)}


def recorded_scene(
    record: dict[str, Any], width: int, height: int, renderer: str = "tiny", ycb: YcbLibrary | None = None
) -> EpisodeScene:
    """An evaluation scene rebuilt from a dataset's scene record (objects at their settled poses)."""
    world = World(renderer=renderer)
    try:
        rebuild_scene(world, record["objects"], ycb)
    except BaseException:
        world.close()
        raise
    light = Light(**{**record["light"], "direction": tuple(record["light"]["direction"])})
    return EpisodeScene(
        world,
        record["scenario"],
        int(record["scene_index"]),
        int(record["seed"]),
        {o["index"]: o for o in record["objects"]},
        light,
        CameraIntrinsics.d415(width, height),
        renderer_kind=renderer,
    )


def held_out_records(path: Path) -> list[dict[str, Any]]:
    return [r for r in DatasetReader(path).records() if r.get("objects")]


def suggest(trial, base: PolicyConfig) -> PolicyConfig:
    lo, hi = SPACE["steps"]
    values = {"steps": trial.suggest_int("steps", lo, hi)}
    for name in ("lr_t", "decay_t", "lr_r", "decay_r"):
        values[name] = trial.suggest_float(name, *SPACE[name])
    return replace(base, **values)


def strict_success(
    records: list[dict],
    planner_factory,
    cfg: PolicyConfig,
    repeats: int,
    seed: int,
    width: int,
    height: int,
    ycb: YcbLibrary | None,
    workers: int = 1,
) -> float:
    """The strict success rate of `cfg` over `records` and `repeats` policy seeds (seed + r)."""
    from shared.evaluation.workers import play_spread

    todo = [(r, i) for r in range(repeats) for i in range(len(records))]
    scores: dict[tuple[int, int], EpisodeScore] = {}

    def play(item: tuple[int, int]) -> dict:
        r, i = item
        scene = recorded_scene(records[i], width, height, ycb=ycb)
        try:
            return asdict(play_episode(scene, planner_factory(cfg, seed + r)).score)
        finally:
            scene.close()

    def done(item: tuple[int, int], record: dict) -> None:
        scores[item] = EpisodeScore(**record)

    def name(item: tuple[int, int]) -> str:
        record = records[item[1]]
        return f"{record['scenario']} scene {record['scene_index']} repeat {item[0]}"

    play_spread(todo, play, workers, done, name)
    ordered = [[scores[(r, i)] for i in range(len(records))] for r in range(repeats)]
    return float(aggregate(ordered)["strict_success"]["mean"])


def tune(
    records: list[dict],
    planner_factory,
    base: PolicyConfig,
    trials: int,
    repeats: int,
    seed: int,
    width: int,
    height: int,
    ycb_root: str | None = None,
    progress=None,
    workers: int = 1,
):
    """Run the study; planner_factory(cfg, seed) -> planner; each trial's episodes in `workers`
    processes. Returns the optuna study."""
    import optuna

    ycb = None
    if any(get_scenario(r["scenario"]).object_set == "ycb" for r in records):
        from scenarios.scene import prepare_ycb
        from scenarios.ycb import resolve_ycb_root

        ycb = prepare_ycb(resolve_ycb_root(ycb_root))
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.GPSampler(seed=seed))

    def objective(trial) -> float:
        cfg = suggest(trial, base)
        return strict_success(records, planner_factory, cfg, repeats, seed, width, height, ycb, workers)

    callbacks = [lambda study, trial: progress(study, trial)] if progress else []
    study.optimize(objective, n_trials=trials, callbacks=callbacks)
    return study


def history(study) -> list[dict[str, Any]]:
    return [{"trial": t.number, "value": t.value, "params": t.params, "state": t.state.name} for t in study.trials]


def plot_history(study, path: Path) -> Path:
    """Each trial's strict success and the best so far, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.engine.plots import save_figure

    values = [t.value for t in study.trials if t.value is not None]
    best = [max(values[: i + 1]) for i in range(len(values))]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(range(len(values)), values, "o", label="trial", alpha=0.6)
    ax.plot(range(len(best)), best, "-", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("strict success")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)
