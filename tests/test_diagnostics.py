"""`fedgrasp diagnose` and what it measures: ranks and drift on a known value, distances to objects,
the policy started at verified grasps, and the command's JSON and one-line errors."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from test_episode import block_scene

from scenarios.cli import main as scenarios_main
from shared.commands import main as fedgrasp
from shared.config.policy import PolicyConfig
from shared.config.presets import get_preset
from shared.evaluation.episode import play_episode
from shared.evaluation.inspecting_planner import (
    DemonstrationStartPlanner,
    InspectingPlanner,
    distance_to_nearest_object,
)
from shared.geometry import Pose
from shared.geometry.transforms import axis_angle_to_quat, quat_multiply
from shared.geometry.workspace import Workspace
from shared.grasp.held_out_value import _one_demonstration, grasp_angle
from shared.grasp.model import GraspValueModel
from shared.nerf.checkpoints import save_backbone
from shared.nerf.model import MVNeRF

DEMO = Pose(np.array([0.05, -0.02, 0.06]), axis_angle_to_quat([1.0, 0.0, 0.0], math.pi))
POLICY = PolicyConfig(candidates=1, batch=1, steps=60, lr_t=0.01, decay_t=0.97, lr_r=0.05, decay_r=0.97)


def quadratic_value(peak: np.ndarray):
    """-|p - peak|^2 / (1 cm)^2: a single peak in position, flat in rotation."""
    centre = torch.tensor(peak, dtype=torch.float32)
    return lambda pos, quat: -((pos - centre) ** 2).sum(-1) / 1e-4 + 0.0 * quat.sum(-1)


def test_a_value_peaked_at_the_demonstration_ranks_it_first_and_keeps_it():
    row = _one_demonstration(
        quadratic_value(DEMO.position), DEMO, POLICY, 191, 24, torch.Generator().manual_seed(0), Workspace()
    )
    assert row["beaten_by_near"] == 0.0 and row["beaten_by_uniform"] == 0.0 and row["best_of_all"] == 1.0
    assert row["drift_m"] < 1e-3 and row["value_gain"] == pytest.approx(0.0, abs=1e-2)


def test_a_peak_elsewhere_shows_as_drift_and_rank():
    peak = DEMO.position + np.array([0.04, 0.0, 0.0])  # 4 cm away: near negatives (2 cm std) often beat it
    row = _one_demonstration(
        quadratic_value(peak), DEMO, POLICY, 191, 24, torch.Generator().manual_seed(0), Workspace()
    )
    assert row["drift_m"] == pytest.approx(0.04, abs=0.005) and row["value_gain"] > 0
    assert row["beaten_by_near"] > 0.1 and row["best_of_all"] == 0.0


def test_grasp_angle_treats_a_half_turn_about_the_approach_axis_as_the_same_grasp():
    q = DEMO.quaternion
    flipped = quat_multiply(q, axis_angle_to_quat([0.0, 0.0, 1.0], math.pi))
    assert grasp_angle(q, flipped) == pytest.approx(0.0, abs=1e-6)
    tilted = quat_multiply(q, axis_angle_to_quat([1.0, 0.0, 0.0], 0.3))
    assert grasp_angle(q, tilted) == pytest.approx(0.3, abs=1e-6)


def test_distance_to_the_nearest_object_box():
    scene = block_scene([(0.0, 0.0)])
    try:
        lo, hi = (np.asarray(c) for c in scene.world.p.getAABB(scene.world.objects[0].body))
        assert distance_to_nearest_object(scene.world, (lo + hi) / 2) == 0.0
        above = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 0.1])
        assert distance_to_nearest_object(scene.world, above) == pytest.approx(0.1, abs=1e-6)
    finally:
        scene.close()


def test_started_at_a_verified_grasp_without_steps_the_policy_executes_it():
    torch.manual_seed(0)
    model = GraspValueModel.create(MVNeRF(get_preset("tiny").nerf), 1, "dgrasp")  # untrained: its value is irrelevant
    cfg = dataclasses.replace(POLICY, steps=0)  # one candidate, no ascent: exactly the start pose is executed
    log: list = []
    scene = block_scene([(0.0, 0.0)])
    try:
        result = play_episode(scene, DemonstrationStartPlanner(model, cfg, 0, log))
    finally:
        scene.close()
    assert result.score.rate("strict_success") == 1.0 and log[0]["started_at_demonstrations"] == 1.0
    assert log[0]["distance_to_object_m"] == 0.0  # the verified grasp's TCP sits inside the block's box
    uniform: list = []
    scene = block_scene([(0.0, 0.0)])
    try:
        play_episode(scene, InspectingPlanner(model, cfg, 0, uniform))
    finally:
        scene.close()
    assert uniform[0]["started_at_demonstrations"] == 0.0 and len(uniform) == 2  # a random pose: fails twice


@pytest.fixture(scope="module")
def tiny_grasp_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("diag")
    data = root / "held.mcap"
    assert (
        scenarios_main(["render", "--scenario", "prism-simple", "--scenes", "2", "--seed", "7", "--out", str(data)])
        == 0
    )
    torch.manual_seed(0)
    backbone = save_backbone(root / "backbone", MVNeRF(get_preset("tiny").nerf), {"step": 0, "views": 1})
    args = ["train-grasp", "--data", str(data), "--variant", "dgrasp", "--backbone", str(backbone)]
    assert fedgrasp([*args, "--steps", "2", "--run-dir", str(root / "run")]) == 0
    return root / "run" / "model.safetensors", data


def test_diagnose_writes_value_and_policy_diagnoses(tiny_grasp_model, tmp_path, capsys):
    model, data = tiny_grasp_model
    policy = tmp_path / "p.toml"
    policy.write_text("candidates = 8\nbatch = 8\nsteps = 2\n")
    out = tmp_path / "diag.json"
    args = ["diagnose", "--grasp-model", str(model), "--data", str(data), "--scenes", "1", "--negatives", "15"]
    assert fedgrasp([*args, "--near", "5", "--policy-config", str(policy), "--workers", "2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    value = result["value"]
    assert value["demonstrations"] == len(value["per_demonstration"]) >= 1
    assert 0.0 <= value["beaten_by_near"]["mean"] <= 1.0 and value["drift_m"]["median"] >= 0.0
    for start in ("uniform_start", "demonstration_start"):
        entry = result["policy"][start]
        assert entry["scenarios"]["prism-simple"]["objects"] >= 1 and entry["per_attempt"]["attempts"] >= 1
    assert result["settings"]["scene_seed"] == 4000  # neither the test nor the tuning scenes
    assert "demonstrations" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--near", "30", "--negatives", "20"], ["--near"]),
        (["--data", "/nonexistent/x.mcap"], ["/nonexistent/x.mcap"]),
    ],
)
def test_diagnose_bad_input_is_one_line(tiny_grasp_model, tmp_path, capsys, extra, words):
    model, data = tiny_grasp_model
    out = tmp_path / "d.json"
    args = ["diagnose", "--grasp-model", str(model), "--data", str(data), "--scenes", "0", *extra, "--out", str(out)]
    assert fedgrasp(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words) and not out.exists()
