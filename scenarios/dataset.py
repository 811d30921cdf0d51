"""Rendering a scenario dataset: N scenes of one scenario into one MCAP file (`scenarios render`).

The function the `scenarios` command, the sites' data (`scenarios.site_data`) and the comparison
call; it checks its inputs and raises `UserError` with one line for a bad one.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from scenarios.scenario import get_scenario
from scenarios.ycb import resolve_ycb_root
from shared.base.errors import UserError
from shared.config.presets import Preset
from shared.dataset import DatasetWriter

TEST_VIEWS = 9  # the 3 source + 6 target views of thesis table 3.2


@dataclass(frozen=True)
class RenderJob:
    """What to render; `scenes` and `views` default to the preset's training scenes and views."""

    scenario: str
    out: Path
    preset: Preset  # its image size and scene counts; its name is recorded in the file
    seed: int = 0
    scenes: int | None = None
    views: int | None = None
    first_scene: int = 0
    test_views: bool = False
    demos: bool = True
    renderer: str = "tiny"
    workers: int = 1
    ycb_root: str | None = None


@dataclass(frozen=True)
class Rendered:
    path: Path
    scenes: int
    views: int
    demos: int
    objects: int


def check_output(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UserError(f"--out {path} is a directory; give a file name such as {path / 'scenes.mcap'}")
    if not parent.is_dir():
        raise UserError(f"--out: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UserError(f"--out: folder {parent} is not writable")


def render_dataset(job: RenderJob) -> Rendered:
    """Render `job` into `job.out` (written under a temporary name, renamed when complete)."""
    from scenarios.renderer import RENDERERS
    from scenarios.scene import SceneJob, prepare_ycb, render_encoded

    spec = get_scenario(job.scenario)
    if job.renderer not in RENDERERS:
        raise UserError(f"unknown renderer {job.renderer!r}; valid renderers: {', '.join(RENDERERS)}")
    check_output(job.out)
    if job.test_views and job.views is not None:
        raise UserError("--views and --test-views exclude each other (test views are the 9 views of table 3.2)")
    if job.first_scene < 0:
        raise UserError(f"--first-scene must be 0 or more, got {job.first_scene}")
    ycb_root = None
    if spec.object_set == "ycb":
        ycb_root = resolve_ycb_root(job.ycb_root)
        prepare_ycb(ycb_root)
    r = job.preset.render
    views = TEST_VIEWS if job.test_views else (job.views or r.views_per_scene)
    scenes = job.scenes or r.train_scenes
    jobs = [
        SceneJob(
            spec.name,
            job.first_scene + k,
            job.seed,
            views,
            r.width,
            r.height,
            job.test_views,
            job.renderer,
            str(ycb_root) if ycb_root else None,
            job.demos,
            position=k,
        )
        for k in range(scenes)
    ]
    info = {
        "scenario": spec.name,
        "preset": job.preset.name,
        "seed": job.seed,
        "views_per_scene": views,
        "width": r.width,
        "height": r.height,
        "test_views": job.test_views,
        "renderer": job.renderer,
        "demonstrations": job.demos,
        "first_scene": job.first_scene,
    }
    with DatasetWriter(job.out, info) as writer:
        pool = multiprocessing.get_context("spawn").Pool(min(job.workers, scenes)) if job.workers > 1 else None
        results = pool.imap(render_encoded, jobs) if pool is not None else map(render_encoded, jobs)
        try:
            for messages, record in tqdm(results, total=scenes, desc=f"render {spec.name}", unit="scene", disable=None):
                writer.write(messages, record)
        finally:
            if pool is not None:
                pool.terminate()
    return Rendered(job.out, writer.scenes, views, writer.demos, writer.objects)
