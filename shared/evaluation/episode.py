"""One simulated grasping episode (thesis 3.3.3): plan on the three source views, grasp, repeat.

An episode is one test scene of a scenario with n objects. Each attempt renders the three fixed
source views of thesis table 3.2 (`test_views()[:3]`), asks the planner for a TCP pose, executes
it with `execute_grasp`, removes a lifted object, and lets the remaining objects settle. It ends
after 2n attempts or once the scene is empty; `shared.evaluation.scoring` turns the attempts into the
strict success rate, the object-lifted rate with recovery and VGN's percent cleared.

Seeds: the test scene of (seed, scenario, index) is drawn from
`scene_rng(seed, f"{scenario}/grasp-eval", index)`. The rendered datasets (training and NVS
test scenes) draw from `scene_rng(seed, scenario, index)`; a different spawn key gives a
statistically independent stream for any seed, so evaluation scenes are never training scenes.
The light is drawn from the same stream right after the scene and kept for the whole episode.

The planner is any callable `planner(views) -> PlannedGrasp`: the caller plugs in the policy and
model (and its randomness); this module knows nothing about them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scenarios.cameras import ViewSpec, test_views
from scenarios.grasping import execute_grasp
from scenarios.renderer import Light, Renderer, sample_light
from scenarios.scenario import build_scene, get_scenario
from scenarios.scene import scene_rng
from scenarios.world import World
from scenarios.ycb import YcbLibrary, resolve_ycb_root
from shared.dataset.scene import CameraView
from shared.evaluation.episode_types import (
    AttemptRecord,
    EpisodeResult,
    EpisodeTimings,
    PlannedGrasp,
    Planner,
    PlannerFactory,
    ScenePlanner,
)
from shared.evaluation.journal import MemoryJournal
from shared.evaluation.outcomes import AttemptOutcome, EpisodeOutcome, episode_outcome, object_label
from shared.evaluation.scoring import (
    METRICS,
    Attempt,
    EpisodeScore,
    aggregate,
    mean_over_scenarios,
    score_episode,
)
from shared.geometry import CameraIntrinsics

if TYPE_CHECKING:
    from shared.evaluation.journal import EpisodeJournal
    from shared.evaluation.recording import EpisodeRecorder

SOURCE_VIEWS = 3  # the first three of test_views(): thesis table 3.2's fixed source views
EVAL_STREAM = "grasp-eval"


def eval_stream(scenario: str) -> str:
    """The seed-stream name of a scenario's grasp-evaluation scenes (disjoint from its datasets')."""
    return f"{scenario}/{EVAL_STREAM}"


@dataclass(frozen=True)
class EpisodeConfig:
    scenario: str
    scene_index: int
    seed: int  # scene seed: the same (seed, scenario, index) always gives the same scene
    width: int = 80
    height: int = 60
    renderer: str = "tiny"  # "tiny" or "egl"
    ycb_root: str | None = None  # for ycb-* scenarios; None: $FEDGRASP_YCB_ROOT or the user cache

    def __post_init__(self) -> None:
        get_scenario(self.scenario)  # a UserError naming the valid scenarios
        if self.scene_index < 0:
            raise ValueError(f"scene index must be >= 0, got {self.scene_index}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")


@dataclass
class EpisodeScene:
    """The live state of an episode: the world, its objects' records and how it is observed.

    `objects` maps a scene-record index to its record (kind, name, prism parts, ...); lifted
    objects leave both `objects` and the world. A planner that needs ground truth (a scripted
    test planner) can read `world` and `objects`."""

    world: World
    scenario: str
    scene_index: int
    seed: int
    objects: dict[int, dict[str, Any]]
    light: Light
    intrinsics: CameraIntrinsics
    views: list[ViewSpec] = field(default_factory=lambda: test_views()[:SOURCE_VIEWS])
    renderer_kind: str = "tiny"
    ycb: YcbLibrary | None = None  # the objects' library (ground-truth planners read their meshes)

    def __post_init__(self) -> None:
        self.initial_objects = len(self.objects)
        self._renderer = Renderer(self.world)

    def observe(self) -> list[CameraView]:
        """The current scene from the source views (RGB, depth, ids)."""
        out = []
        for spec in self.views:
            pose = spec.pose()
            rgb, depth, ids = self._renderer.render(self.intrinsics, pose, self.light)
            out.append(CameraView(self.intrinsics, pose, rgb, depth, ids))
        return out

    def record(self, attempt: int) -> dict[str, Any]:
        """The scene record now (objects at their current poses), in the dataset's record layout."""
        objects = [
            {**self.objects[o.index], "pose": self.world.pose(o.body).as_array().tolist()} for o in self.world.objects
        ]
        return {
            "scenario": self.scenario,
            "scene_index": self.scene_index,
            "seed": self.seed,
            "objects": objects,
            "light": self.light.to_record(),
            "views": [v.to_record() for v in self.views],
            "demos": [],
            "renderer": self.renderer_kind,
            "attempt": attempt,
        }

    def close(self) -> None:
        self.world.close()


def open_scene(cfg: EpisodeConfig, ycb: YcbLibrary | None = None) -> EpisodeScene:
    """Build the evaluation scene of `cfg` in a fresh world (the caller closes it)."""
    spec = get_scenario(cfg.scenario)
    if spec.object_set == "ycb" and ycb is None:
        ycb = YcbLibrary(resolve_ycb_root(cfg.ycb_root), report=False)
    rng = scene_rng(cfg.seed, eval_stream(cfg.scenario), cfg.scene_index)
    world = World(renderer=cfg.renderer)
    try:
        records = build_scene(world, spec, rng, ycb)
        light = sample_light(rng)
    except BaseException:
        world.close()
        raise
    return EpisodeScene(
        world,
        cfg.scenario,
        cfg.scene_index,
        cfg.seed,
        {r["index"]: r for r in records},
        light,
        CameraIntrinsics.d415(cfg.width, cfg.height),
        renderer_kind=cfg.renderer,
        ycb=ycb,
    )


def play_episode(
    scene: EpisodeScene, planner: Planner, recorder: EpisodeRecorder | None = None, build_seconds: float = 0.0
) -> EpisodeResult:
    """Run the attempts of an episode on an already built scene (up to 2n, or until empty)."""
    n = scene.initial_objects
    if n < 1:
        raise ValueError("an episode needs a scene with at least one object")
    world = scene.world
    labels = {i: object_label(r) for i, r in scene.objects.items()}
    records: list[AttemptRecord] = []
    render_s = 0.0
    while len(records) < 2 * n and world.objects:
        k = len(records)
        t0 = time.perf_counter()
        views = scene.observe()
        render_s += time.perf_counter() - t0
        if recorder is not None:
            recorder.observation(k, scene.record(k), views)
        t1 = time.perf_counter()
        if isinstance(planner, ScenePlanner):
            planner.see(scene)
        planned = planner(views)
        if not isinstance(planned, PlannedGrasp):
            raise TypeError(f"the planner must return a PlannedGrasp, got {type(planned).__name__}")
        t2 = time.perf_counter()
        distance = world.surface_distance(planned.pose.position)
        outcome = execute_grasp(world, planned.pose)
        if outcome.success and outcome.object_index is not None:
            world.remove_object(outcome.object_index)
            scene.objects.pop(outcome.object_index, None)
        world.settle()
        t3 = time.perf_counter()
        record = AttemptRecord(
            Attempt(outcome.success, outcome.object_index), outcome.stage, planned.pose, t2 - t1, t3 - t2, distance
        )
        records.append(record)
        if recorder is not None:
            recorder.attempt(k, planned, record)
    if recorder is not None:  # the final state, so the last attempt's effect can be seen
        t0 = time.perf_counter()
        views = scene.observe()
        render_s += time.perf_counter() - t0
        recorder.observation(len(records), scene.record(len(records)), views)
    score = score_episode([r.attempt for r in records], n)
    timings = EpisodeTimings(
        build_seconds, render_s, sum(r.planner_seconds for r in records), sum(r.simulation_seconds for r in records)
    )
    result = EpisodeResult(scene.scenario, scene.scene_index, n, tuple(records), score, timings, labels)
    if recorder is not None:
        recorder.summary(result.summary())
    return result


def run_episode(
    cfg: EpisodeConfig, planner: Planner, recorder: EpisodeRecorder | None = None, ycb: YcbLibrary | None = None
) -> EpisodeResult:
    """Build the evaluation scene of `cfg` and play one episode on it with `planner`."""
    t0 = time.perf_counter()
    scene = open_scene(cfg, ycb)
    try:
        if recorder is not None:
            recorder.start(
                {
                    "scenario": cfg.scenario,
                    "scene_index": cfg.scene_index,
                    "seed": cfg.seed,
                    "width": cfg.width,
                    "height": cfg.height,
                    "renderer": cfg.renderer,
                    "objects": scene.initial_objects,
                    "seed_stream": eval_stream(cfg.scenario),
                }
            )
        return play_episode(scene, planner, recorder, build_seconds=time.perf_counter() - t0)
    finally:
        scene.close()


# --- evaluation over scenarios and repeats ------------------------------------------------------


def _public(stats: dict[str, Any]) -> dict[str, Any]:
    """The issue's JSON shape: each metric's mean and std, and the object and attempt counts."""
    out: dict[str, Any] = {m: {"mean": float(stats[m]["mean"]), "std": float(stats[m]["std"])} for m in METRICS}
    out["objects"] = int(stats["objects"])
    out["attempts"] = int(stats["attempts"])
    return out


def recording_path(record_dir: Path, scenario: str, scene_index: int, repeat: int) -> Path:
    return Path(record_dir) / f"{scenario}-scene{scene_index:04d}-repeat{repeat:02d}.mcap"


def evaluate_scenarios(
    scenarios: Sequence[str],
    scenes: int | Mapping[str, int],
    repeats: int,
    planner_factory: PlannerFactory,
    seed: int,
    *,
    width: int = 80,
    height: int = 60,
    renderer: str = "tiny",
    ycb_root: str | None = None,
    scene_seed: int | None = None,
    record_dir: Path | None = None,
    record_top: int = 32,
    progress: bool = True,
    on_episode: Callable[[int, EpisodeResult], None] | None = None,
    journal: EpisodeJournal | MemoryJournal | None = None,
    on_outcome: Callable[[EpisodeOutcome], None] | None = None,
    workers: int = 1,
    on_planner_log: Callable[[tuple[str, int, int], list], None] | None = None,
) -> dict[str, Any]:
    """Evaluate a planner on `scenes` test scenes per scenario (or `scenes[scenario]`), `repeats` times:
    repeat r plans with `planner_factory(seed + r)`, a fresh planner per episode, on the same scenes
    (scene seed `scene_seed`, default `seed`). Returns {"scenarios": {S: {"strict_success": {"mean",
    "std"}, ..., "objects", "attempts"}}, "mean", "episodes"}: rates pooled over a repeat's scenes,
    mean and population std over repeats (`scoring.aggregate`), every episode's per-object record.
    `on_episode(repeat, result)` sees every episode played here, `on_outcome` every outcome,
    `on_planner_log(key, rows)` the `log` of planners that keep one (from workers too); a `journal`'s
    episodes are not played again. `workers` > 1: forked processes, the outcomes of one."""
    from tqdm import tqdm

    shared = (seed if scene_seed is None else scene_seed, width, height, renderer, ycb_root)
    configs = _episode_configs(scenarios, scenes, repeats, shared)
    ycb = _shared_ycb(list(configs), ycb_root)
    episode, logs = _episode_player(planner_factory, ycb, record_dir, seed, record_top)
    total = sum(len(c) for c in configs.values()) * repeats
    bar = tqdm(total=total, desc="grasp episodes", unit="episode", disable=None if progress else True)
    ahead: set[tuple[str, int, int]] = set()  # played by the workers, counted on the bar as they arrived

    def played(cfg: EpisodeConfig, r: int) -> EpisodeOutcome:
        key = (cfg.scenario, cfg.scene_index, r)
        if key not in ahead:
            bar.update(1)
        outcome = _outcome(cfg, r, seed + r, episode, journal, on_episode, on_outcome)
        if key in logs and on_planner_log is not None:
            on_planner_log(key, logs.pop(key))
        return outcome

    try:
        if workers > 1:
            journal = journal if journal is not None else MemoryJournal()
            ahead |= _play_in_workers(configs, repeats, seed, (episode, logs), journal, workers, bar, on_planner_log)
        per_scenario, episodes = _scenarios(configs, repeats, played)
    finally:
        bar.close()
    return {
        "scenarios": {s: _public(v) for s, v in per_scenario.items()},
        "mean": _public(mean_over_scenarios(list(per_scenario.values()))),
        "episodes": [e.to_record() for e in episodes],
    }


def _episode_player(
    planner_factory: PlannerFactory, ycb: YcbLibrary | None, record_dir: Path | None, seed: int, record_top: int
) -> tuple[Callable[[EpisodeConfig, int], EpisodeResult], dict[tuple[str, int, int], list]]:
    """episode(cfg, r): the episode played by a fresh planner seeded seed + r (recorded under
    `record_dir` if given), and the dict it fills with each episode's planner log (`log`, if it keeps one)."""
    if record_dir is not None:
        Path(record_dir).mkdir(parents=True, exist_ok=True)
    logs: dict[tuple[str, int, int], list] = {}

    def episode(cfg: EpisodeConfig, r: int) -> EpisodeResult:
        planner = planner_factory(seed + r)
        result = _one_episode(cfg, planner, ycb, record_dir, r, seed + r, record_top)
        logs[(cfg.scenario, cfg.scene_index, r)] = list(getattr(planner, "log", ()))
        return result

    return episode, logs


def _episode_configs(
    scenarios: Sequence[str], scenes: int | Mapping[str, int], repeats: int, shared: tuple
) -> dict[str, list[EpisodeConfig]]:
    names = list(dict.fromkeys(scenarios))
    count = {s: scenes if isinstance(scenes, int) else scenes[s] for s in names}
    _checked(names, min(count.values(), default=0), repeats)
    return {s: [EpisodeConfig(s, i, *shared) for i in range(count[s])] for s in names}


def _play_in_workers(configs, repeats, seed, played, journal, workers, bar, on_log) -> set[tuple[str, int, int]]:
    """The episodes not in the journal, played in `workers` processes and journalled as they arrive
    (`played`: the episode function and the planner logs it fills; each log travels back with its
    outcome to `on_log`); returns their keys."""
    from shared.evaluation.workers import play_spread

    episode, logs = played

    todo = [
        (cfg, r)
        for scenario_configs in configs.values()
        for cfg in scenario_configs
        for r in range(repeats)
        if (cfg.scenario, cfg.scene_index, r) not in journal
    ]

    def play(item: tuple[EpisodeConfig, int]) -> dict:
        cfg, r = item
        outcome = outcome_of(episode(cfg, r), cfg, r, seed + r).to_record()
        return {"outcome": outcome, "log": logs.pop((cfg.scenario, cfg.scene_index, r))}

    def done(item: tuple[EpisodeConfig, int], payload: dict) -> None:
        journal.add(EpisodeOutcome.from_record(payload["outcome"]))
        if on_log is not None:
            on_log((item[0].scenario, item[0].scene_index, item[1]), payload["log"])
        bar.update(1)

    def name(item: tuple[EpisodeConfig, int]) -> str:
        return f"{item[0].scenario} scene {item[0].scene_index} repeat {item[1]}"

    play_spread(todo, play, workers, done, name)
    return {(cfg.scenario, cfg.scene_index, r) for cfg, r in todo}


def _scenarios(
    configs: dict[str, list[EpisodeConfig]], repeats: int, played: Callable[[EpisodeConfig, int], EpisodeOutcome]
) -> tuple[dict[str, Any], list[EpisodeOutcome]]:
    """Every scenario's aggregate (`scoring.aggregate` over repeats) and every episode's outcome, in order."""
    per_scenario: dict[str, Any] = {}
    episodes: list[EpisodeOutcome] = []
    for s, scenario_configs in configs.items():
        scores: list[list[EpisodeScore]] = [[] for _ in range(repeats)]
        for cfg in scenario_configs:
            for r in range(repeats):
                outcome = played(cfg, r)
                episodes.append(outcome)
                scores[r].append(outcome.score())
        per_scenario[s] = aggregate(scores)
    return per_scenario, episodes


def outcome_of(result: EpisodeResult, cfg: EpisodeConfig, repeat: int, planner_seed: int) -> EpisodeOutcome:
    """The per-object outcome record of a played episode."""
    attempts = [
        AttemptOutcome(k, a.attempt.lifted, a.attempt.object_index, a.stage, float(a.tcp_distance_m))
        for k, a in enumerate(result.attempts)
    ]
    return episode_outcome(
        cfg.scenario,
        cfg.scene_index,
        cfg.seed,
        eval_stream(cfg.scenario),
        repeat,
        planner_seed,
        result.labels,
        attempts,
    )


def _outcome(
    cfg: EpisodeConfig,
    repeat: int,
    planner_seed: int,
    play: Callable[[EpisodeConfig, int], EpisodeResult],
    journal: EpisodeJournal | MemoryJournal | None,
    on_episode: Callable[[int, EpisodeResult], None] | None,
    on_outcome: Callable[[EpisodeOutcome], None] | None = None,
) -> EpisodeOutcome:
    """The outcome of one episode: from the journal, else played (and journalled); shown to `on_outcome`."""
    key = (cfg.scenario, cfg.scene_index, repeat)
    if journal is not None and key in journal:
        outcome = journal.outcomes[key]
    else:
        result = play(cfg, repeat)
        outcome = outcome_of(result, cfg, repeat, planner_seed)
        if journal is not None:
            journal.add(outcome)
        if on_episode is not None:
            on_episode(repeat, result)
    if on_outcome is not None:
        on_outcome(outcome)
    return outcome


def _checked(scenarios: Sequence[str], scenes: int, repeats: int) -> list[str]:
    names = list(dict.fromkeys(scenarios))
    if not names:
        raise ValueError("no scenarios to evaluate")
    if scenes < 1 or repeats < 1:
        raise ValueError(f"scenes and repeats must be >= 1, got {scenes} and {repeats}")
    return names


def _shared_ycb(names: list[str], ycb_root: str | None) -> YcbLibrary | None:
    """One YCB library for all episodes (it reports each object's fallbacks once)."""
    if not any(get_scenario(s).object_set == "ycb" for s in names):
        return None
    from scenarios.scene import prepare_ycb

    return prepare_ycb(resolve_ycb_root(ycb_root))


def _one_episode(
    cfg: EpisodeConfig,
    planner: Planner,
    ycb: YcbLibrary | None,
    record_dir: Path | None,
    repeat: int,
    planner_seed: int,
    record_top: int,
) -> EpisodeResult:
    if record_dir is None:
        return run_episode(cfg, planner, None, ycb)
    from shared.evaluation.recording import EpisodeRecorder

    with EpisodeRecorder(
        recording_path(record_dir, cfg.scenario, cfg.scene_index, repeat),
        top=record_top,
        info={"repeat": repeat, "planner_seed": planner_seed},
    ) as recorder:
        return run_episode(cfg, planner, recorder, ycb)
