"""The four scenarios and how a scene of each is built: objects chosen, placed apart or piled.

`prism-simple` / `ycb-simple`: up to 5 objects lying flat (in their resting pose), apart.
`prism-clutter` / `ycb-clutter`: up to 5 objects dropped onto a small area and left to settle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scenarios import prisms
from shared.base.errors import UserError
from shared.config.scenario_names import SCENARIOS as SCENARIO_NAMES
from shared.config.scenario_names import check_scenario
from shared.geometry import Pose
from shared.geometry.transforms import axis_angle_to_quat, random_quaternion

if TYPE_CHECKING:  # the world module loads PyBullet; commands that only list scenarios need not
    from scenarios.world import SceneObject, World
    from scenarios.ycb import YcbLibrary

MAX_OBJECTS = 5
SIMPLE_GAP = 0.02  # minimum clearance between objects' footprint circles (m)
SCENE_ATTEMPTS = 20


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    object_set: str  # "prism" or "ycb"
    arrangement: str  # "simple" or "clutter"
    max_objects: int = MAX_OBJECTS


def _spec(name: str) -> ScenarioSpec:
    object_set, arrangement = name.split("-")  # e.g. "prism-clutter"
    return ScenarioSpec(name, object_set, arrangement)


SCENARIOS: dict[str, ScenarioSpec] = {name: _spec(name) for name in SCENARIO_NAMES}


def get_scenario(name: str) -> ScenarioSpec:
    return SCENARIOS[check_scenario(name)]


def _add(world: World, item: dict, pose: Pose, ycb: YcbLibrary | None) -> SceneObject:
    if item["kind"] == "prism":
        return world.add_prism(prisms.prism_from_record(item["prism"]), pose)
    assert ycb is not None  # ycb objects are only chosen or recorded with a library
    return world.add_ycb(ycb, item["name"], pose)


def _choose_objects(spec: ScenarioSpec, rng: np.random.Generator, ycb: YcbLibrary | None) -> list[dict]:
    n = int(rng.integers(1, spec.max_objects + 1))
    if spec.object_set == "prism":
        return [
            {"kind": "prism", "name": p.shape, "prism": p.to_record()}
            for p in (prisms.sample_prism(rng) for _ in range(n))
        ]
    if ycb is None or not ycb.names:
        raise UserError(f"scenario {spec.name} needs YCB objects; pass --ycb-root")
    names = rng.choice(ycb.names, size=min(n, len(ycb.names)), replace=False)
    return [{"kind": "ycb", "name": str(name)} for name in names]


def _drop_to_table(world: World, obj: SceneObject, clearance: float = 0.002) -> float:
    """Shift a body straight down/up so its lowest point is `clearance` above the table; returns its radius."""
    pose = world.pose(obj.body)
    lo, hi = world.aabb(obj.body)
    world.p.resetBasePositionAndOrientation(
        obj.body, (pose.position + [0, 0, clearance - lo[2]]).tolist(), pose.quaternion.tolist()
    )
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]]) - pose.position[:2]
    return float(np.linalg.norm(corners, axis=1).max())


def _place_apart(world: World, items: list[dict], rng: np.random.Generator, ycb: YcbLibrary | None) -> list[dict]:
    ws = world.workspace
    placed: list[tuple[np.ndarray, float]] = []
    kept = []
    for item in items:
        yaw = rng.uniform(-np.pi, np.pi)
        obj = _add(world, item, Pose(np.array([0.0, 0.0, 1.0]), axis_angle_to_quat([0, 0, 1], yaw)), ycb)
        radius = _drop_to_table(world, obj)
        for _ in range(200):
            limit = np.maximum([ws.half_x - radius, ws.half_y - radius], 0.0)  # large objects: centre inside
            xy = rng.uniform(-limit, limit)
            if all(np.linalg.norm(xy - c) > radius + r + SIMPLE_GAP for c, r in placed):
                break
        else:  # no room left: this scene gets fewer objects
            world.remove_object(obj.index)
            continue
        pose = world.pose(obj.body)
        world.p.resetBasePositionAndOrientation(obj.body, [xy[0], xy[1], pose.position[2]], pose.quaternion.tolist())
        placed.append((xy, radius))
        kept.append(item)
    world.settle(max_steps=480)
    return kept


def _pile(world: World, items: list[dict], rng: np.random.Generator, ycb: YcbLibrary | None) -> list[dict]:
    centre = rng.uniform(-0.05, 0.05, size=2)
    for k, item in enumerate(items):
        r, phi = 0.06 * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        xy = centre + r * np.array([np.cos(phi), np.sin(phi)])
        _add(world, item, Pose(np.array([xy[0], xy[1], 0.12 + 0.05 * k]), random_quaternion(rng)), ycb)
        world.step(72)
    world.settle(max_steps=1440)
    return items


def _all_inside(world: World) -> bool:
    return all(world.workspace.contains(world.pose(o.body).position, margin=0.0) for o in world.objects)


def build_scene(world: World, spec: ScenarioSpec, rng: np.random.Generator, ycb: YcbLibrary | None) -> list[dict]:
    """Populate an empty `world` with a random scene of `spec`; returns the object records.

    A scene whose objects end up outside the workspace (one rolled or slid off) is drawn anew.
    """
    for _ in range(SCENE_ATTEMPTS):
        world.reset()
        items = _choose_objects(spec, rng, ycb)
        kept = (_place_apart if spec.arrangement == "simple" else _pile)(world, items, rng, ycb)
        if world.objects and _all_inside(world):
            return [
                {**item, "index": o.index, "pose": world.pose(o.body).as_array().tolist()}
                for item, o in zip(kept, world.objects)
            ]
    raise RuntimeError(f"could not build a {spec.name} scene with every object inside the workspace")


def rebuild_scene(world: World, objects: list[dict], ycb: YcbLibrary | None) -> None:
    """Recreate a recorded scene: every object at its recorded (settled) pose, at rest."""
    world.reset()
    for item in sorted(objects, key=lambda o: o["index"]):
        obj = _add(world, item, Pose.from_array(np.array(item["pose"])), ycb)
        if obj.index != item["index"]:
            raise ValueError("scene record object indices must be 0, 1, 2, ...")
