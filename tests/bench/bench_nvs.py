"""Benchmark: novel-view evaluation, images per second ("render in large ray batches under
inference mode, encode each source set once").

For tiny and small a one-scene prism-simple test set (thesis table 3.2's 3 source + 6 target views,
no demonstrations) is rendered with the real `scenarios render --test-views`, and a freshly
initialised backbone (timing does not depend on the weights) is evaluated on it with 1 view:

- *evaluate_dataset*: what `eval-nerf` and the studies run (encode each source set once, render every
  target in `ray_chunk` rays a call under `torch.inference_mode`, PSNR and SSIM; no LPIPS weights here);
- *4096 rays a call*: the same images rendered with the ray chunk the evaluator used before (4096), on
  the same model and sources: the chunk's share of the speed-up, side by side in one run.

The field itself also changed (no per-view input concatenation, flat rows); that part of the
before/after is in bench_nerf.py's field rows and the issue's closing note (measured against the
previous commit). Output: stdout and `$FEDGRASP_BENCH_OUT/nvs.md`.
"""

from __future__ import annotations

import time

import benchkit
import pytest
import torch
from benchkit import fresh_backbone

from scenarios.cli import main as scenarios_main
from shared.config.presets import get_preset
from shared.dataset import DatasetReader
from shared.nerf.data import view_tensors
from shared.nerf.evaluate import evaluate_dataset, nearest_source, ray_chunk, render_view, split_views

SEED = 0
PRESETS = ("tiny",) if benchkit.SMOKE else ("tiny", "small")  # a smoke run: tiny only
OLD_CHUNK = 4096  # rays per call before the large batches

log = benchkit.logger("bench_nvs")
report = benchkit.report_fixture(
    "nvs.md", "# Novel-view evaluation throughput (`tests/bench/bench_nvs.py`)", ("machine", "nvs")
)
threads = benchkit.threads_fixture()


@pytest.fixture(scope="module")
def test_sets(tmp_path_factory):
    out = tmp_path_factory.mktemp("nvs")
    paths = {}
    for name in PRESETS:
        path = out / f"{name}.mcap"
        args = ["render", "--scenario", "prism-simple", "--scenes", "1", "--preset", name, "--test-views"]
        assert scenarios_main([*args, "--no-demos", "--seed", "1", "--out", str(path)]) == 0
        paths[name] = path
    return paths


def old_chunk_seconds(model, path) -> tuple[float, int]:
    """Every target view of the file rendered from its nearest source with OLD_CHUNK rays a call."""
    reader = DatasetReader(path)
    scene = reader.scene(0)
    sources, targets = split_views(scene)
    t = view_tensors(scene.views)
    start = time.perf_counter()
    for target in targets:
        s = nearest_source(scene, sources, target)
        with torch.no_grad():
            enc = model.encode(t["images"][[s]][None], t["K"][[s]][None], t["camera_from_world"][[s]][None])
        H, W = scene.views[target].rgb.shape[:2]
        render_view(model, enc, t["K"][target], t["world_from_camera"][target], H, W, chunk=OLD_CHUNK)
    reader.close()
    return time.perf_counter() - start, len(targets)


def test_nvs_images_per_second(report, threads, test_sets):
    rows = []
    for name in PRESETS:
        preset = get_preset(name)
        model = fresh_backbone(name, SEED)
        log(f"nvs: {name}, evaluate_dataset")
        start = time.perf_counter()
        scores = evaluate_dataset(model, test_sets[name], 1, torch.device("cpu"), None, None)
        now = time.perf_counter() - start
        log(f"nvs: {name}, {OLD_CHUNK} rays a call")
        old, images = old_chunk_seconds(model, test_sets[name])
        assert len(scores) == images == 6 and now > 0 and old > 0
        s = preset.nerf.sampling
        rows.append(
            f"| {name} | {preset.render.width}x{preset.render.height} | {s.coarse} + {s.coarse + s.fine} | {images} | "
            f"{ray_chunk(model, 1)} | **{images / now:.3f}** | {images / old:.3f} | {old / now:.2f} | "
            f"{torch.get_num_threads()} |"
        )
    report["nvs"] = [
        "## Images per second, 1 view (one prism-simple test scene, 6 target views)",
        "",
        "| preset | image | samples per ray (coarse + fine field) | images | rays a call | evaluate_dataset img/s "
        f"| {OLD_CHUNK} rays a call img/s | ratio | threads |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
    ]
