"""The clip variant (thesis 5.2) at tiny: items carry a prompt, the CLIP grid of their view and the
other objects' grasps; a short training run lowers its losses; the saved model reloads exactly and
values depend on the prompt."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file
from tiny_clip import write_tiny_clip

from shared.commands import main as fedgrasp
from shared.config.presets import get_preset
from shared.grasp.data import MAX_OTHERS, GraspSampleDataset
from shared.grasp.language import LanguageInputs, project, tcp_image_vectors
from shared.grasp.model import load_grasp_model
from shared.language.clip import load_clip
from shared.nerf.checkpoints import save_backbone
from shared.nerf.model import MVNeRF


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    return write_tiny_clip(tmp_path_factory.mktemp("clip"))


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    torch.manual_seed(0)
    return save_backbone(
        tmp_path_factory.mktemp("bb") / "model", MVNeRF(get_preset("tiny").nerf), {"step": 0, "views": 1}
    )


def test_clip_projection_matches_the_geometry_modules():
    from shared.geometry import CameraIntrinsics, spherical_camera_pose
    from shared.geometry.camera import project_points

    pose = spherical_camera_pose(0.8, 40, 30)
    intr = CameraIntrinsics.d415(80, 60)
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (5, 3))
    uv, _ = project_points(pts, pose, intr)
    got = project(
        torch.tensor(pts, dtype=torch.float32)[None],
        torch.tensor(intr.K, dtype=torch.float32)[None],
        torch.tensor(pose.inverse().matrix(), dtype=torch.float32)[None],
    )[0]
    assert np.allclose(got.numpy(), uv, atol=1e-3)


@pytest.mark.slow
def test_clip_items_carry_prompt_grid_and_the_other_objects_grasps(datasets, tiny_clip):
    clip = load_clip(tiny_clip)
    ds = GraspSampleDataset([datasets["prism-simple"]], num_views=1, seed=3, clip=clip)
    item = ds[0]
    assert item["clip_grid"].shape == (7, 7, clip.dim) and item["text"].shape == (clip.dim,)
    assert item["others"].shape == (MAX_OTHERS, 7) and item["others_mask"].dtype == torch.bool
    again = ds[0]
    assert all(torch.equal(item[k], again[k]) for k in item)
    prompts = ds.prompts()
    assert len(prompts) == len(ds) and all(p["prompts"] for p in prompts)
    with pytest.raises(Exception, match="1-view"):
        GraspSampleDataset([datasets["prism-simple"]], num_views=3, seed=3, clip=clip)
    ignored = GraspSampleDataset([datasets["prism-simple"]], num_views=1, seed=3, clip=clip, other_objects="ignored")
    assert "others" not in ignored[0] and torch.equal(ignored[0]["text"], item["text"])
    with pytest.raises(Exception, match="one of negatives, ignored"):
        GraspSampleDataset([datasets["prism-simple"]], num_views=1, seed=3, clip=clip, other_objects="positives")


@pytest.fixture(scope="module")
def trained(datasets, backbone, tiny_clip, tmp_path_factory):
    run = tmp_path_factory.mktemp("clip-run") / "clip"
    argv = ["train-grasp", "--data", str(datasets["prism-simple"]), "--variant", "clip", "--views", "1"]
    argv += ["--backbone", str(backbone), "--clip-model", str(tiny_clip), "--preset", "tiny", "--steps", "30"]
    assert fedgrasp([*argv, "--run-dir", str(run)]) == 0
    return run


@pytest.mark.slow
def test_clip_training_lowers_its_loss_and_the_model_reloads(trained, datasets, tiny_clip):
    run = trained
    lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
    for key in ("pose_loss", "trajectory_loss"):
        assert np.mean([ln[key] for ln in lines[-2:]]) < np.mean([ln[key] for ln in lines[:2]]) - 0.02, key
    model, sidecar = load_grasp_model(run / "model.safetensors")
    assert sidecar["variant"] == "clip" and sidecar["clip_model"] == str(tiny_clip)
    stored = load_file(run / "model.safetensors")
    assert all(np.array_equal(v.numpy(), stored[f"readout.{k}"]) for k, v in model.readout.state_dict().items())
    saved = json.loads((run / "prompts.json").read_text())
    assert saved["scenes"] and all("text" in p for s in saved["scenes"] for p in s["prompts"])
    # the value of the same pose differs between prompts
    clip = load_clip(tiny_clip)
    ds = GraspSampleDataset([datasets["prism-simple"]], num_views=1, seed=0, clip=clip)
    item = ds[0]
    images, K, cfw = item["images"][None], item["K"][None], item["camera_from_world"][None]
    sources = model.encode(images, K, cfw)
    pos, quat = item["grasp"][None, None, :3], item["grasp"][None, None, 3:]
    H, W = images.shape[-2:]
    values = []
    for query in ("pick up red block", "take blue cross"):
        lang = LanguageInputs(item["clip_grid"][None], K[:, 0], cfw[:, 0], H, W, clip.text([query]))
        values.append(float(model.values(sources, pos, quat, language=lang)))
        assert tcp_image_vectors(lang, pos).shape == (1, 1, clip.dim)
    assert values[0] != values[1]


FAST_POLICY = "candidates = 16\nsteps = 2\nbatch = 16\n"


@pytest.mark.slow
def test_clip_language_eval_end_to_end(trained, tmp_path, capsys):
    policy = tmp_path / "fast.toml"
    policy.write_text(FAST_POLICY)
    out = tmp_path / "language.json"
    argv = ["eval-grasp", "--language", "--grasp-model", str(trained / "model.safetensors"), "--scenes", "2"]
    assert fedgrasp([*argv, "--repeats", "2", "--policy-config", str(policy), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for who in ("clip", "random"):
        assert set(result[who]) >= {"success", "colour", "shape", "both", "confusion", "prompts", "outcomes"}
        assert len(result[who]["per_repeat"]) == 2
        for attribute in ("shape", "colour"):
            assert (tmp_path / f"language-{who}-{attribute}.png").stat().st_size > 0
    assert result["random"]["success"]["mean"] == 1.0
    captured = capsys.readouterr()
    assert "eval-grasp --language: success" in captured.err
    table = (tmp_path / "language.md").read_text()  # table 5.7, the thesis's numbers beside ours
    assert "| CLIP policy | thesis | 0.933 | 0.614 | 0.772 | 0.578 |" in table and "| random | thesis | - |" in table
    assert f"{result['clip']['both']['mean']:.3f}" in table and "### Table 5.7" in captured.out
    # the grasp model must be a clip one
    assert fedgrasp(["eval-grasp", "--language", "--out", str(tmp_path / "x.json")]) == 2


@pytest.mark.slow
def test_clip_plan_with_a_prompt(trained, datasets, tmp_path, capsys):
    from calibrated_views import calibrated_views

    images, cams = calibrated_views(datasets["prism-simple"], 0, tmp_path)
    policy = tmp_path / "fast.toml"
    policy.write_text(FAST_POLICY)
    base = ["plan", "--grasp-model", str(trained / "model.safetensors"), *images]
    base += ["--calibration", str(cams), "--policy-config", str(policy), "--top", "3"]
    poses = {}
    for prompt in ("pick up the red L-shape", "take a blue cross"):
        out = tmp_path / f"{prompt[-5:]}.json"
        assert fedgrasp([*base, "--prompt", prompt, "--out", str(out)]) == 0
        plan = json.loads(out.read_text())
        assert plan["prompt"] == prompt and len(plan["grasps"]) == 3
        poses[prompt] = plan["grasps"]
    assert poses["pick up the red L-shape"] != poses["take a blue cross"]  # the prompt steers the values
    assert fedgrasp([*base, "--out", str(tmp_path / "none.json")]) == 2
    assert "a clip grasp model needs --prompt" in capsys.readouterr().err
