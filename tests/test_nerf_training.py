"""Training: the schedule, deterministic samples, overfitting one scene, checkpoints, resume."""

import dataclasses
import json
import subprocess
import sys

import pytest
import torch

import shared.nerf.backbone_run as run_module
from scenarios.cli import main as scenarios
from shared.base.errors import UserError
from shared.config.nerf import TrainConfig
from shared.config.presets import get_preset
from shared.metrics import psnr
from shared.nerf.backbone_run import train_run
from shared.nerf.checkpoints import load_backbone, save_backbone
from shared.nerf.data import ViewSampleDataset, view_tensors
from shared.nerf.evaluate import render_view
from shared.nerf.model import MVNeRF
from shared.nerf.schedule import lr_factor

FEDGRASP = [sys.executable, "-m", "shared.commands"]


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("nerf") / "one.mcap"
    assert (
        scenarios(
            [
                "render",
                "--scenario",
                "prism-simple",
                "--scenes",
                "1",
                "--views",
                "4",
                "--seed",
                "2",
                "--no-demos",
                "--out",
                str(path),
            ]
        )
        == 0
    )
    return path


def tiny(**train):
    preset = get_preset("tiny")
    return dataclasses.replace(preset, nerf_train=dataclasses.replace(preset.nerf_train, **train))


def test_paper_schedule_matches_table_3_1():
    cfg = TrainConfig()
    assert lr_factor(0, 500_000, cfg) == pytest.approx(1 / 10_000)
    assert lr_factor(9_999, 500_000, cfg) == pytest.approx(1.0)
    assert lr_factor(10_000, 500_000, cfg) == 1.0 and lr_factor(449_999, 500_000, cfg) == 1.0
    assert lr_factor(450_000, 500_000, cfg) == 0.1 and lr_factor(499_999, 500_000, cfg) == 0.1


def test_samples_are_deterministic_per_epoch(scene_file):
    ds = ViewSampleDataset([scene_file], num_sources=3, seed=1)
    a, b = ds[0], ds[0]
    assert all(torch.equal(a[k], b[k]) for k in a)
    ds.epoch = 1
    c = ds[0]
    assert a["src_images"].shape == (3, 3, 60, 80)
    assert not (torch.equal(a["tgt_image"], c["tgt_image"]) and torch.equal(a["src_images"], c["src_images"]))


def test_too_few_views_is_a_user_error(scene_file):
    with pytest.raises(UserError, match="at least 5"):
        ViewSampleDataset([scene_file], num_sources=4)


@pytest.mark.slow
def test_tiny_model_overfits_one_scene(scene_file, tmp_path):
    preset = tiny(log_every=50, checkpoint_every=10_000)
    torch.manual_seed(0)

    def view_psnr(model):
        scene = ViewSampleDataset([scene_file], 1).readers[0].scene(0)
        t = view_tensors(scene.views)
        sources = model.encode(t["images"][None, 1:2], t["K"][None, 1:2], t["camera_from_world"][None, 1:2])
        rgb, _ = render_view(model, sources, t["K"][0], t["world_from_camera"][0], 60, 80)
        return psnr(rgb, scene.views[0].rgb / 255.0)

    before = view_psnr(MVNeRF(preset.nerf))
    final = train_run([scene_file], 1, preset, tmp_path / "run", steps=300, seed=0)
    model, _ = load_backbone(final)
    after = view_psnr(model)
    assert after > before + 6.0, (before, after)
    lines = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == [50, 100, 150, 200, 250, 300]
    assert lines[-1]["loss"] < 0.5 * lines[0]["loss"]


def test_checkpoint_round_trip(tmp_path):
    model = MVNeRF(get_preset("tiny").nerf)
    save_backbone(tmp_path / "m", model, {"step": 7})
    loaded, sidecar = load_backbone(tmp_path / "m.safetensors")
    assert sidecar["step"] == 7 and sidecar["kind"] == "mvnerf" and "torch" in sidecar["versions"]
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k


def test_resume_continues_exactly(scene_file, tmp_path, monkeypatch):
    preset = tiny(log_every=1, checkpoint_every=3)
    straight = train_run([scene_file], 1, preset, tmp_path / "a", steps=6, seed=3)

    real_save = run_module.save_backbone

    def crash_after_step_3(stem, model, sidecar):
        path = real_save(stem, model, sidecar)
        if stem.name == "step-0000003":
            raise KeyboardInterrupt  # the process dies right after its first checkpoint
        return path

    monkeypatch.setattr(run_module, "save_backbone", crash_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        train_run([scene_file], 1, preset, tmp_path / "b", steps=6, seed=3)
    monkeypatch.setattr(run_module, "save_backbone", real_save)
    with pytest.raises(UserError, match="--resume"):
        train_run([scene_file], 1, preset, tmp_path / "b", steps=6, seed=3)
    resumed = train_run([scene_file], 1, preset, tmp_path / "b", resume=True, seed=3)
    # a resume never trains to another length or seed than the run's own, and says so (it once exited 0)
    with pytest.raises(UserError, match=r"^--resume: --steps 12 differs from the run's 6 in .*leave --steps out"):
        train_run([scene_file], 1, preset, tmp_path / "b", resume=True, steps=12)
    with pytest.raises(UserError, match=r"^--resume: --seed 4 differs from the run's 3"):
        train_run([scene_file], 1, preset, tmp_path / "b", resume=True, seed=4)
    assert train_run([scene_file], 1, preset, tmp_path / "b", resume=True, steps=6) == resumed  # the same: fine

    a, _ = load_backbone(straight)
    b, _ = load_backbone(resumed)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), f"{k} differs after resume"
    la = [json.loads(s) for s in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(s) for s in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lb] == [1, 2, 3, 4, 5, 6]
    assert [x["loss"] for x in la] == [x["loss"] for x in lb]


def run(*args):
    return subprocess.run(FEDGRASP + list(args), capture_output=True, text=True)


@pytest.mark.slow
def test_bad_inputs(scene_file, tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"no mcap here")
    for args in (
        ["train-nerf", "--data", str(garbage), "--run-dir", str(tmp_path / "r1")],
        ["train-nerf", "--data", str(tmp_path / "missing.mcap"), "--run-dir", str(tmp_path / "r2")],
        ["train-nerf", "--data", str(scene_file), "--run-dir", str(tmp_path / "r3"), "--resume"],
        ["train-nerf", "--data", str(scene_file), "--run-dir", str(tmp_path / "r4"), "--preset", "huge"],
        ["train-nerf", "--data", str(scene_file), "--run-dir", str(tmp_path / "r5"), "--views", "2"],
        ["eval-nerf", "--checkpoint", str(garbage), "--data", str(scene_file), "--out", str(tmp_path / "x.json")],
    ):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_mismatched_checkpoint_and_non_test_data(scene_file, tmp_path):
    model = MVNeRF(get_preset("tiny").nerf)
    save_backbone(tmp_path / "m", model, {"step": 0})
    sidecar = json.loads((tmp_path / "m.json").read_text())
    sidecar["nerf"]["field"]["width"] = 48  # claims a different architecture than the tensors hold
    (tmp_path / "m.json").write_text(json.dumps(sidecar))
    r = run(
        "eval-nerf",
        "--checkpoint",
        str(tmp_path / "m.safetensors"),
        "--data",
        str(scene_file),
        "--out",
        str(tmp_path / "r.json"),
    )
    assert r.returncode == 2 and "do not match" in r.stderr
    save_backbone(tmp_path / "ok", model, {"step": 0})
    r = run(
        "eval-nerf",
        "--checkpoint",
        str(tmp_path / "ok.safetensors"),
        "--data",
        str(scene_file),
        "--out",
        str(tmp_path / "r.json"),
    )
    assert r.returncode == 2 and "--test-views" in r.stderr and not (tmp_path / "r.json").exists()
