"""Language-conditioned grasping in simulation (thesis 5.2.2, table 5.7): grasp the object a prompt names.

An episode is a prism-simple scene with 2 to 5 objects (scenes of the `prism-simple/language-eval`
seed stream with fewer objects are passed over), seen from the three fixed source views. Its
objects are prompted in a random order, one attempt each; a lifted object is removed, and an
object lifted before its turn is not prompted. Each prompt names the object's colour and shape
("pick up the red L-shape": the metrics judge both; verb and article drawn as in training). Per
attempt: physical success (an object was lifted) and, judged on the object nearest the attempted
TCP position whatever was lifted, whether its colour, its shape and both match the prompt. The
random baseline picks a present object uniformly and counts as lifted (thesis). Rates per repeat,
then mean and population std over repeats; confusion counts (prompted -> nearest) over all. Every
prompt's outcome is kept with its scene index, seed stream, repeat and turn in the scene.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios.grasping import execute_grasp
from scenarios.scenario import build_scene, get_scenario
from scenarios.scene import scene_rng
from scenarios.world import World
from shared.evaluation.episode import EpisodeScene
from shared.geometry import CameraIntrinsics, Pose
from shared.language.prompts import VERBS, Prompt, indefinite_article

SCENARIO = "prism-simple"
STREAM = f"{SCENARIO}/language-eval"
MIN_OBJECTS = 2
METRICS = ("success", "colour", "shape", "both")
PromptPlanner = Callable[[list, Prompt], Pose]  # (views, prompt) -> the TCP pose to execute


@dataclass(frozen=True)
class PromptOutcome:
    prompt: Prompt
    lifted: bool
    nearest: int  # scene-record index of the object nearest the attempted grasp
    colour: str  # that object's colour and shape
    shape: str

    @property
    def matches(self) -> dict[str, bool]:
        colour, shape = self.colour == self.prompt.colour, self.shape == self.prompt.shape
        return {"success": self.lifted, "colour": colour, "shape": shape, "both": colour and shape}


def full_prompt(obj: dict, index: int, rng: np.random.Generator) -> Prompt:
    """An evaluation prompt: colour and shape both named, verb and article drawn."""
    prism = obj["prism"]
    verb = VERBS[int(rng.integers(len(VERBS)))]
    article = "the" if rng.random() < 0.5 else indefinite_article(str(prism["colour"]))
    return Prompt(index, verb, article, str(prism["colour"]), str(prism["shape"]))


def language_scenes(seed: int, count: int, width: int, height: int, renderer: str = "tiny"):
    """The first `count` scenes of the language stream with at least 2 objects, opened one by one
    (the caller closes each): yields (scene index, EpisodeScene)."""
    spec, index, found = get_scenario(SCENARIO), 0, 0
    while found < count:
        rng = scene_rng(seed, STREAM, index)
        world = World(renderer=renderer)
        records = build_scene(world, spec, rng, None)
        if len(records) < MIN_OBJECTS:
            world.close()
            index += 1
            continue
        from scenarios.renderer import sample_light

        light = sample_light(rng)
        objects = {r["index"]: r for r in records}
        yield index, EpisodeScene(world, SCENARIO, index, seed, objects, light, CameraIntrinsics.d415(width, height))
        found, index = found + 1, index + 1


def play_prompts(scene: EpisodeScene, plan: PromptPlanner | None, rng: np.random.Generator) -> list[PromptOutcome]:
    """Prompt each object of the scene once, in a random order; `plan` None: the random baseline."""
    out = []
    for index in rng.permutation(sorted(scene.objects)).tolist():
        if index not in scene.objects:  # lifted before its turn
            continue
        prompt = full_prompt(scene.objects[index], index, rng)
        if plan is None:
            present = sorted(scene.objects)
            out.append(_outcome(prompt, True, present[int(rng.integers(len(present)))], scene))
            continue
        pose = plan(scene.observe(), prompt)
        outcome = _outcome(prompt, False, _nearest(scene, pose.position), scene)  # judged before the grasp moves it
        result = execute_grasp(scene.world, pose)
        if result.success and result.object_index is not None:
            scene.world.remove_object(result.object_index)
            scene.objects.pop(result.object_index, None)
        scene.world.settle()
        out.append(PromptOutcome(prompt, bool(result.success), outcome.nearest, outcome.colour, outcome.shape))
    return out


def _nearest(scene: EpisodeScene, position: np.ndarray) -> int:
    """The present object whose centre is nearest `position`."""
    by_index = {o.index: o for o in scene.world.objects}
    distance = {i: float(np.linalg.norm(scene.world.pose(by_index[i].body).position - position)) for i in scene.objects}
    return min(distance, key=lambda i: distance[i])


def _outcome(prompt: Prompt, lifted: bool, nearest: int, scene: EpisodeScene) -> PromptOutcome:
    prism = scene.objects[nearest]["prism"]
    return PromptOutcome(prompt, lifted, nearest, str(prism["colour"]), str(prism["shape"]))


def rates(outcomes: list[PromptOutcome]) -> dict[str, float]:
    return {m: float(np.mean([o.matches[m] for o in outcomes])) if outcomes else 0.0 for m in METRICS}


def confusion(outcomes: list[PromptOutcome], attribute: str, labels: list[str]) -> list[list[int]]:
    """Counts[prompted][nearest] of `attribute` ("colour" or "shape") over `labels`."""
    at = {label: k for k, label in enumerate(labels)}
    counts = [[0] * len(labels) for _ in labels]
    for o in outcomes:
        counts[at[getattr(o.prompt, attribute)]][at[getattr(o, attribute)]] += 1
    return counts


def summary(per_repeat: list[list[PromptOutcome]]) -> dict[str, Any]:
    """Mean and std over repeats of each rate, and the prompt count."""
    table = [rates(o) for o in per_repeat]
    return {
        **{
            m: {"mean": float(np.mean([t[m] for t in table])), "std": float(np.std([t[m] for t in table]))}
            for m in METRICS
        },
        "prompts": sum(len(o) for o in per_repeat),
        "per_repeat": table,
    }


def outcome_record(o: PromptOutcome) -> dict[str, Any]:
    return {
        "prompt": o.prompt.to_record(),
        "lifted": o.lifted,
        "nearest": o.nearest,
        "colour": o.colour,
        "shape": o.shape,
    }


def evaluate_language(
    planner_factory: Callable[[int], PromptPlanner] | None,
    scenes: int,
    repeats: int,
    seed: int,
    *,
    width: int = 80,
    height: int = 60,
    renderer: str = "tiny",
    progress: bool = True,
) -> dict[str, Any]:
    """Table 5.7 for a planner (`planner_factory(seed)` per repeat; None: the random baseline) on
    `scenes` scenes, `repeats` times (the same scenes; prompt order and words drawn per repeat)."""
    from tqdm import tqdm

    per_repeat: list[list[PromptOutcome]] = [[] for _ in range(repeats)]
    records: list[dict[str, Any]] = []
    bar = tqdm(total=scenes * repeats, desc="language episodes", unit="episode", disable=None if progress else True)
    try:
        for r in range(repeats):
            plan = planner_factory(seed + r) if planner_factory is not None else None
            for index, scene in language_scenes(seed, scenes, width, height, renderer):
                try:
                    played = play_prompts(scene, plan, np.random.default_rng([seed + r, index]))
                finally:
                    scene.close()
                per_repeat[r] += played
                records += [
                    {"scene": index, "seed_stream": STREAM, "repeat": r, "turn": k, **outcome_record(o)}
                    for k, o in enumerate(played)
                ]
                bar.update(1)
    finally:
        bar.close()
    flat = [o for rep in per_repeat for o in rep]  # the rates and confusions are of these outcomes
    from scenarios.prisms import PALETTE, PRISM_SHAPES

    return {
        **summary(per_repeat),
        "confusion": {
            "shape": {"labels": list(PRISM_SHAPES), "counts": confusion(flat, "shape", list(PRISM_SHAPES))},
            "colour": {"labels": list(PALETTE), "counts": confusion(flat, "colour", list(PALETTE))},
        },
        "outcomes": records,
    }


def confusion_figure(result: dict[str, Any], attribute: str, title: str):
    """A matplotlib figure of one confusion matrix (rows: prompted, columns: nearest object), row-normalised."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = result["confusion"][attribute]
    counts = np.asarray(data["counts"], dtype=float)
    rows = counts.sum(1, keepdims=True)
    share = np.divide(counts, rows, out=np.zeros_like(counts), where=rows > 0)
    fig, ax = plt.subplots(figsize=(1.2 + 0.55 * len(data["labels"]), 1.0 + 0.5 * len(data["labels"])))
    ax.imshow(share, vmin=0, vmax=1, cmap="Blues")
    ax.set_xticks(range(len(data["labels"])), data["labels"], rotation=45, ha="right")
    ax.set_yticks(range(len(data["labels"])), data["labels"])
    ax.set_xlabel("nearest object")
    ax.set_ylabel("prompted")
    ax.set_title(title)
    for i in range(len(share)):
        for j in range(len(share)):
            if counts[i, j]:
                ax.text(j, i, f"{int(counts[i, j])}", ha="center", va="center", fontsize=7)
    fig.tight_layout()
    return fig
