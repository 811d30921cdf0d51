"""Rendering one scene of a scenario end to end: build, render every view, demonstrate grasps.

`render_scene` is a pure function of its `SceneJob`, so scenes can be rendered in any order and
in any process with identical results: each scene draws from its own seed sequence
(dataset seed, scenario, scene index), and each job uses a fresh PyBullet client.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from scenarios.cameras import random_views, test_views
from scenarios.demonstrations import demonstrate
from scenarios.renderer import Renderer, sample_light
from scenarios.scenario import build_scene, get_scenario
from scenarios.world import World
from scenarios.ycb import YcbLibrary
from shared.dataset.scene import CameraView, SceneData
from shared.dataset.writer import EncodedMessage, encode_scene
from shared.geometry import CameraIntrinsics


@dataclass(frozen=True)
class SceneJob:
    scenario: str
    index: int
    seed: int
    views: int  # random views per scene (ignored when test_views)
    width: int
    height: int
    test_views: bool = False
    renderer: str = "tiny"
    ycb_root: str | None = None
    demonstrations: bool = True
    position: int = 0  # place of the scene in its file (index - first scene of the shard)


def scene_rng(seed: int, scenario: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(zlib.crc32(scenario.encode()), index)))


def render_scene(job: SceneJob) -> SceneData:
    spec = get_scenario(job.scenario)
    rng = scene_rng(job.seed, job.scenario, job.index)
    # Fallbacks are reported by whoever prepares the job (see `prepare_ycb`), not once per scene.
    # render_dataset always sets ycb_root for ycb scenarios
    ycb = YcbLibrary(Path(cast(str, job.ycb_root)), report=False) if spec.object_set == "ycb" else None
    world = World(renderer=job.renderer)
    try:
        objects = build_scene(world, spec, rng, ycb)
        light = sample_light(rng)
        views = test_views() if job.test_views else random_views(rng, job.views)
        intrinsics = CameraIntrinsics.d415(job.width, job.height)
        renderer = Renderer(world)
        scene_views = []
        for view in views:
            pose = view.pose()
            rgb, depth, ids = renderer.render(intrinsics, pose, light)
            scene_views.append(CameraView(intrinsics, pose, rgb, depth, ids))
        demos, tries = [], 0
        if job.demonstrations:
            for obj, rec in zip(list(world.objects), objects):
                demo, n = demonstrate(world, obj, rec, ycb, rng)
                tries += n
                if demo is not None:
                    demos.append(demo)
        record = {
            "scenario": job.scenario,
            "scene_index": job.index,
            "seed": job.seed,
            "objects": objects,
            "light": light.to_record(),
            "views": [v.to_record() for v in views],
            "demos": [{"object": d.object_index, "samples": len(d.trajectory)} for d in demos],
            "demo_tries": tries,
            "renderer": job.renderer,
        }
        return SceneData(job.index, record, scene_views, demos)
    finally:
        world.close()


def render_encoded(job: SceneJob) -> tuple[list[EncodedMessage], dict]:
    """Worker entry point: the scene's MCAP messages (images PNG-encoded here) and its record."""
    scene = render_scene(job)
    return encode_scene(scene, job.position), scene.record


def prepare_ycb(root: Path) -> YcbLibrary:
    """Build the render cache for every object under `root` once, reporting each fallback."""
    library = YcbLibrary(root)
    for name in library.names:
        library.asset(name)
    return library
