"""eval-grasp, tune and plan end to end at tiny scale, on a briefly trained grasp model."""

import json

import numpy as np
import pytest
import torch
from calibrated_views import calibrated_views

from shared.commands import main as fedgrasp
from shared.config.policy import load_policy_config
from shared.config.presets import get_preset
from shared.nerf.checkpoints import save_backbone
from shared.nerf.model import MVNeRF

FAST_POLICY = "candidates = 16\nsteps = 2\nbatch = 16\n"


@pytest.fixture(scope="module")
def grasp_model(tmp_path_factory, datasets):
    root = tmp_path_factory.mktemp("grasp")
    torch.manual_seed(0)
    backbone = save_backbone(root / "backbone", MVNeRF(get_preset("tiny").nerf), {"step": 0, "views": 1})
    assert (
        fedgrasp(
            [
                "train-grasp",
                "--data",
                str(datasets["prism-simple"]),
                "--variant",
                "grasp",
                "--backbone",
                str(backbone),
                "--steps",
                "4",
                "--run-dir",
                str(root / "run"),
            ]
        )
        == 0
    )
    policy = root / "policy.toml"
    policy.write_text(FAST_POLICY)
    return root / "run" / "model.safetensors", policy


@pytest.mark.slow
def test_eval_grasp_writes_the_issue_json(grasp_model, ycb_root, tmp_path):
    model, policy = grasp_model
    out = tmp_path / "results.json"
    assert (
        fedgrasp(
            [
                "eval-grasp",
                "--grasp-model",
                str(model),
                "--scenarios",
                "prism-simple,ycb-clutter",
                "--scenes",
                "1",
                "--repeats",
                "2",
                "--policy-config",
                str(policy),
                "--seed",
                "5",
                "--ycb-root",
                str(ycb_root),
                "--record",
                str(tmp_path / "rec"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert set(result["scenarios"]) == {"prism-simple", "ycb-clutter"}
    for entry in [*result["scenarios"].values(), result["mean"]]:
        for metric in ("strict_success", "lifted_with_recovery", "percent_cleared"):
            assert set(entry[metric]) >= {"mean", "std"} and 0.0 <= entry[metric]["mean"] <= 1.0
        assert entry["objects"] >= 1 and 1 <= entry["attempts"] <= 2 * entry["objects"]
    assert len(list((tmp_path / "rec").glob("*.mcap"))) == 4  # 2 scenes x 2 repeats


@pytest.mark.slow
def test_tune_writes_a_loadable_policy_and_its_history(grasp_model, datasets, tmp_path):
    model, _ = grasp_model
    out = tmp_path / "best.toml"
    assert (
        fedgrasp(
            [
                "tune",
                "--grasp-model",
                str(model),
                "--data",
                str(datasets["prism-simple"]),
                "--scenes",
                "1",
                "--trials",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    best = load_policy_config(out)
    assert 8 <= best.steps <= 32 and 0 <= best.lr_t <= 0.4 and 0 <= best.lr_r <= np.pi / 2
    hist = json.loads((tmp_path / "best-history.json").read_text())
    assert len(hist["trials"]) == 2 and hist["best_value"] == max(t["value"] for t in hist["trials"])
    assert (tmp_path / "best-history.png").stat().st_size > 0


def test_plan_from_calibrated_images(grasp_model, datasets, tmp_path, capsys):
    model, policy = grasp_model
    images, _ = calibrated_views(datasets["prism-simple"], 0, tmp_path)
    out = tmp_path / "poses.json"
    args = [
        "plan",
        "--grasp-model",
        str(model),
        *images,
        "--calibration",
        str(tmp_path / "cams.json"),
        "--top",
        "3",
        "--policy-config",
        str(policy),
    ]
    assert fedgrasp([*args, "--out", str(out)]) == 0
    grasps = json.loads(out.read_text())["grasps"]
    assert [g["rank"] for g in grasps] == [1, 2, 3]
    values = [g["value"] for g in grasps]
    assert values == sorted(values, reverse=True)
    for g in grasps:
        p, q = np.array(g["position"]), np.array(g["quaternion_xyzw"])
        assert (
            abs(np.linalg.norm(q) - 1) < 1e-5
            and np.all(p >= np.array([-0.25, -0.25, 0]) - 1e-6)
            and np.all(p <= np.array([0.25, 0.25, 0.3]) + 1e-6)
        )
    again = tmp_path / "again.json"
    assert fedgrasp([*args, "--out", str(again)]) == 0
    assert json.loads(again.read_text())["grasps"] == grasps  # deterministic for a seed
    assert fedgrasp([*args[:-4], "--calibration", str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert "missing.json" in capsys.readouterr().err


@pytest.mark.slow
def test_plan_from_a_transforms_json_equals_plan_from_the_same_calibrated_images(grasp_model, datasets, tmp_path):
    from scenarios.cli import main as scenarios

    model, policy = grasp_model
    images, cams = calibrated_views(datasets["prism-simple"], 0, tmp_path)
    common = ["plan", "--grasp-model", str(model), "--top", "3", "--policy-config", str(policy)]
    assert fedgrasp([*common, *images, "--calibration", str(cams), "--out", str(tmp_path / "ours.json")]) == 0
    assert scenarios(["export", str(datasets["prism-simple"]), "--scene", "0", "--out", str(tmp_path / "ns")]) == 0
    transforms = str(tmp_path / "ns" / "transforms.json")
    assert fedgrasp([*common, "--transforms", transforms, "--out", str(tmp_path / "theirs.json")]) == 0
    ours, theirs = (json.loads((tmp_path / f"{n}.json").read_text())["grasps"] for n in ("ours", "theirs"))
    assert len(ours) == 3
    for a, b in zip(ours, theirs, strict=True):  # the same views through the other convention: the same plan
        assert np.allclose(a["position"], b["position"], atol=1e-5) and abs(a["value"] - b["value"]) < 1e-4
