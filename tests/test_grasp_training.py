"""Grasp-value training end to end at tiny scale: data, the frozen backbone, losses, resume, landscapes."""

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from shared.commands import main as fedgrasp
from shared.config.presets import get_preset
from shared.grasp.data import GraspSampleDataset, trajectory_window
from shared.grasp.model import load_grasp_model
from shared.nerf.checkpoints import save_backbone
from shared.nerf.model import MVNeRF


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    torch.manual_seed(0)
    path = save_backbone(
        tmp_path_factory.mktemp("backbone") / "model", MVNeRF(get_preset("tiny").nerf), {"step": 0, "views": 1}
    )
    return path


def metrics(run_dir):
    return [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_trajectory_window_holds_the_final_pose():
    traj = np.arange(8 * 7, dtype=float).reshape(8, 7)
    cur, nxt = trajectory_window(traj, 5)
    assert np.array_equal(cur[:3], traj[5:8]) and np.array_equal(cur[3:], np.repeat(traj[7:], 3, 0))
    assert np.array_equal(nxt[:2], traj[6:8]) and np.array_equal(nxt[2:], np.repeat(traj[7:], 4, 0))


def test_samples_pair_views_and_a_demonstration_of_one_scene(datasets):
    ds = GraspSampleDataset([datasets["prism-simple"]], num_views=1, seed=3)
    a, b = ds[0], ds[0]
    assert all(torch.equal(a[k], b[k]) for k in a)  # deterministic per (seed, epoch, item)
    assert a["images"].shape[0] == 1 and a["window"].shape == (6, 7) and a["grasp"].shape == (7,)
    ds.epoch = 1
    assert any(not torch.equal(a[k], ds[0][k]) for k in a)


@pytest.mark.slow
def test_dgrasp_training_lowers_both_losses_and_keeps_the_backbone_bit_identical(datasets, backbone, tmp_path):
    before = load_file(backbone)
    run = tmp_path / "dgrasp"
    assert (
        fedgrasp(
            [
                "train-grasp",
                "--data",
                str(datasets["prism-simple"]),
                "--variant",
                "dgrasp",
                "--views",
                "1",
                "--backbone",
                str(backbone),
                "--preset",
                "tiny",
                "--steps",
                "30",
                "--run-dir",
                str(run),
            ]
        )
        == 0
    )
    lines = metrics(run)
    first, last = lines[:2], lines[-2:]
    for key in ("pose_loss", "trajectory_loss"):
        assert np.mean([ln[key] for ln in last]) < np.mean([ln[key] for ln in first]) - 0.02, key
    model, sidecar = load_grasp_model(run / "model.safetensors")
    assert sidecar["variant"] == "dgrasp" and sidecar["step"] == 30
    for key, value in model.backbone.state_dict().items():
        assert np.array_equal(value.numpy(), before[key]), key  # the frozen backbone did not move, bit for bit
    # a landscape around a demonstrated grasp, from the trained model
    out = tmp_path / "landscape"
    assert (
        fedgrasp(
            [
                "landscape",
                "--grasp-model",
                str(run / "model.safetensors"),
                "--data",
                str(datasets["prism-simple"]),
                "--scene",
                "0",
                "--resolution",
                "5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert len(list(out.glob("landscape-*.png"))) == 15 and (out / "landscapes.png").stat().st_size > 0
    data = json.loads((out / "landscape.json").read_text())
    assert len(data["pairs"]) == 15 and all(len(p["values"]) == 5 for p in data["pairs"].values())
    centre = {p["centre"] for p in data["pairs"].values()}
    assert max(centre) - min(centre) < 1e-4  # every patch is centred on the same grasp


@pytest.mark.slow
def test_resume_continues_exactly(datasets, backbone, tmp_path, monkeypatch):
    args = [
        "train-grasp",
        "--data",
        str(datasets["prism-simple"]),
        "--variant",
        "grasp",
        "--backbone",
        str(backbone),
        "--preset",
        "tiny",
    ]
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert fedgrasp([*args, "--steps", "25", "--run-dir", str(whole)]) == 0
    assert fedgrasp([*args, "--steps", "25", "--run-dir", str(part)]) == 0
    # drop everything after the step-20 checkpoint, then resume
    for p in (part / "checkpoints").glob("step-0000025*"):
        p.unlink()
    (part / "model.safetensors").unlink()
    assert fedgrasp([*args, "--steps", "25", "--run-dir", str(part), "--resume"]) == 0
    assert fedgrasp([*args, "--steps", "30", "--run-dir", str(part), "--resume"]) == 2  # not its length: refused
    a, b = load_file(whole / "model.safetensors"), load_file(part / "model.safetensors")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert [ln["loss"] for ln in metrics(whole)] == [ln["loss"] for ln in metrics(part)]
    # TensorBoard shows the value landscape at each checkpoint, and drawing it changes nothing trained
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    import shared.grasp.readout_run as readout_run

    shown = EventAccumulator(str(whole), size_guidance={"images": 0})
    shown.Reload()
    assert sorted(shown.Tags()["images"]) == ["landscape/r_x-r_y", "landscape/t_x-t_y"]
    assert [e.step for e in shown.Images("landscape/t_x-t_y")] == [20, 25]
    monkeypatch.setattr(readout_run, "_landscape_pictures", lambda model, data: {})
    assert fedgrasp([*args, "--steps", "25", "--run-dir", str(tmp_path / "blind")]) == 0
    c = load_file(tmp_path / "blind" / "model.safetensors")
    assert all(np.array_equal(a[k], c[k]) for k in a)


def test_bad_inputs(datasets, backbone, tmp_path, capsys):
    data = str(datasets["prism-simple"])
    assert fedgrasp(["train-grasp", "--data", data, "--variant", "dgrasp", "--run-dir", str(tmp_path / "a")]) == 2
    assert "--backbone" in capsys.readouterr().err
    assert (
        fedgrasp(
            [
                "train-grasp",
                "--data",
                str(tmp_path / "none.mcap"),
                "--variant",
                "grasp",
                "--backbone",
                str(backbone),
                "--run-dir",
                str(tmp_path / "b"),
            ]
        )
        == 2
    )
    assert "not found" in capsys.readouterr().err
    assert (
        fedgrasp(
            ["train-grasp", "--data", data, "--variant", "grasp", "--backbone", data, "--run-dir", str(tmp_path / "c")]
        )
        == 2
    )
    with pytest.raises(SystemExit):
        fedgrasp(["train-grasp", "--data", data, "--variant", "nope", "--run-dir", str(tmp_path / "d")])


def test_base_variant_trains_backbone_and_readout_jointly_with_three_views(datasets, tmp_path):
    run = tmp_path / "base"
    assert (
        fedgrasp(
            [
                "train-grasp",
                "--data",
                str(datasets["prism-simple"]),
                "--variant",
                "base",
                "--views",
                "3",
                "--preset",
                "tiny",
                "--steps",
                "3",
                "--run-dir",
                str(run),
            ]
        )
        == 0
    )
    model, sidecar = load_grasp_model(run / "model.safetensors")
    assert sidecar["variant"] == "base" and model.views == 3 and sidecar["backbone"] is None
    from shared.nerf.build import build_model

    init, _ = build_model(get_preset("tiny"), None, 0)
    moved = [
        k
        for k, v in model.backbone.state_dict().items()
        if v.is_floating_point() and not torch.equal(v, init.state_dict()[k])
    ]
    assert moved  # the backbone trained too


def test_base_variant_starts_from_given_vit_weights_and_records_them(datasets, backbone, tmp_path, capsys):
    import hashlib

    from safetensors.torch import load_file
    from timm_checkpoint import write_timm_checkpoint

    vit = write_timm_checkpoint(tmp_path / "vit.safetensors", seed=3)
    run = tmp_path / "base"
    args = ["train-grasp", "--data", str(datasets["prism-simple"]), "--variant", "base", "--steps", "1"]
    assert fedgrasp([*args, "--vit-weights", str(vit), "--run-dir", str(run)]) == 0
    model, sidecar = load_grasp_model(run / "model.safetensors")
    assert sidecar["vit_pretrained"] and sidecar["vit_weights"] == str(vit)
    assert sidecar["vit_sha256"] == hashlib.sha256(vit.read_bytes()).hexdigest()
    # one step at the ViT's rate (1e-4) moves the weights only a little away from the checkpoint's
    start = load_file(str(vit))["blocks.0.mlp.fc1.weight"]
    now = model.backbone.encoder.vit.state_dict()["blocks.0.mlp.fc1.weight"]
    assert (now - start).abs().max() < 1e-3 < start.abs().max()
    # grasp and dgrasp keep their backbone's ViT: --vit-weights is refused there
    frozen = ["--variant", "dgrasp", "--backbone", str(backbone), "--vit-weights", str(vit)]
    assert fedgrasp([*args[:3], *frozen, "--run-dir", str(tmp_path / "d")]) == 2
    assert "--variant base" in capsys.readouterr().err
