"""eval-nerf end to end: table 3.2 targets, results layout, PNGs, LPIPS with and without weights."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from scenarios.cli import main as scenarios
from shared.config.presets import get_preset
from shared.nerf.checkpoints import save_backbone
from shared.nerf.model import MVNeRF

FEDGRASP = [sys.executable, "-m", "shared.commands"]
ALEXNET_SHAPES = {
    "features.0": (64, 3, 11, 11),
    "features.3": (192, 64, 5, 5),
    "features.6": (384, 192, 3, 3),
    "features.8": (256, 384, 3, 3),
    "features.10": (256, 256, 3, 3),
}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    for scenario in ("prism-simple", "prism-clutter"):
        assert (
            scenarios(
                [
                    "render",
                    "--scenario",
                    scenario,
                    "--scenes",
                    "1",
                    "--test-views",
                    "--no-demos",
                    "--out",
                    str(d / f"{scenario}.mcap"),
                ]
            )
            == 0
        )
    torch.manual_seed(0)
    save_backbone(d / "model", MVNeRF(get_preset("tiny").nerf), {"step": 0})
    g = torch.Generator().manual_seed(0)
    alexnet = {}
    for name, shape in ALEXNET_SHAPES.items():
        alexnet[f"{name}.weight"] = torch.randn(shape, generator=g) * 0.05
        alexnet[f"{name}.bias"] = torch.zeros(shape[0])
    torch.save(alexnet, d / "alexnet.pth")
    return d


def evaluate(d, views, *extra):
    out = d / f"results-{views}v{len(extra)}.json"
    r = subprocess.run(
        FEDGRASP
        + [
            "eval-nerf",
            "--checkpoint",
            str(d / "model.safetensors"),
            "--data",
            str(d / "prism-simple.mcap"),
            str(d / "prism-clutter.mcap"),
            "--views",
            str(views),
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        env={"TORCH_HOME": str(d / "no-torch-home"), "PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 0, r.stderr
    return out, json.loads(out.read_text())


@pytest.mark.slow
def test_results_layout_and_pngs_without_lpips_weights(setup):
    out, res = evaluate(setup, 3)
    assert set(res["scenarios"]) == {"prism-simple", "prism-clutter"}
    for s in res["scenarios"].values():
        assert s["images"] == 6 and np.isfinite(s["psnr"]) and 0 < s["ssim"] <= 1 and s["lpips"] is None
    assert res["mean"]["psnr"] == pytest.approx(np.mean([s["psnr"] for s in res["scenarios"].values()]))
    assert res["mean"]["lpips"] is None and "alexnet" in res["lpips_unavailable"].lower()
    pngs = sorted((out.parent / f"{out.stem}-renders").glob("*.png"))
    assert len(pngs) == 12
    import cv2

    assert cv2.imread(str(pngs[0])).shape == (60, 240, 3)  # render | depth | ground truth


@pytest.mark.slow
def test_one_view_model_and_lpips_from_a_local_file(setup):
    _, res = evaluate(setup, 1, "--lpips-weights", str(setup / "alexnet.pth"), "--no-png")
    assert "lpips_unavailable" not in res
    for s in res["scenarios"].values():
        assert s["lpips"] is not None and s["lpips"] > 0
    assert res["mean"]["lpips"] == pytest.approx(np.mean([s["lpips"] for s in res["scenarios"].values()]))


def test_a_model_that_renders_nan_scores_black_pixels_not_a_nan_mean(datasets):
    """A broken backbone (e.g. under heavy DP noise) renders NaN: its images score as black, so the
    means stay finite; a healthy model's render is untouched (checked against the same call)."""
    from shared.dataset import DatasetReader
    from shared.nerf.data import view_tensors
    from shared.nerf.evaluate import render_view

    torch.manual_seed(0)
    model = MVNeRF(get_preset("tiny").nerf)
    scene = DatasetReader(datasets["prism-simple"]).scene(0)
    t = view_tensors(scene.views)
    encoded = model.eval().encode(t["images"][:1][None], t["K"][:1][None], t["camera_from_world"][:1][None])
    H, W = scene.views[1].rgb.shape[:2]
    healthy, _ = render_view(model, encoded, t["K"][1], t["world_from_camera"][1], H, W)
    assert np.isfinite(healthy).all() and healthy.max() > 0
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    rgb, depth = render_view(model, encoded, t["K"][1], t["world_from_camera"][1], H, W)
    assert np.array_equal(rgb, np.zeros_like(rgb)) and np.all(depth == model.cfg.sampling.far)
