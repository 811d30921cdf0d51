"""Budgets by branching (`shared.studies.budgets`): the branch point of each budget, and a branch of
a trunk that equals the plain run of its budget, weights and optimiser state included."""

import dataclasses
import json

import pytest
import torch

from scenarios.cli import main as scenarios
from shared.config.nerf import TrainConfig
from shared.config.presets import get_preset
from shared.nerf.backbone_run import train_run
from shared.nerf.checkpoints import load_backbone
from shared.nerf.schedule import EpochSchedule, Schedule, lr_factor
from shared.studies.budgets import branch_local_run, branch_round


def test_the_branch_point_is_the_last_round_before_the_drop():
    cfg = TrainConfig()  # the thesis's: the drop at 0.9 of the run
    for budget, expected in ((10, 9), (20, 18), (40, 36), (80, 72), (1, 0)):
        assert branch_round(budget, 10, [37, 12, 5], cfg) == expected
    # a drop inside a round: the branch starts at that round's beginning, at the site whose drop is earliest
    early = dataclasses.replace(cfg, finetune_fraction=0.55)
    assert branch_round(4, 4, [10], early) == 2  # drop at step 22 of 40: round 3 holds it
    assert branch_round(4, 4, [10, 5], early) == 2


def test_a_plain_schedule_is_the_thesis_one_and_a_trunk_never_drops():
    cfg = TrainConfig()
    for step in (0, 9_999, 10_000, 449_999, 450_000, 499_999):
        assert Schedule.plain(500_000).factor(step, cfg) == lr_factor(step, 500_000, cfg)
    trunk = EpochSchedule(10, None).in_steps(100)
    assert trunk.factor(5, cfg) == Schedule.plain(1000).factor(5, cfg)  # the 10-round run's warm-up
    assert trunk.factor(10**6, cfg) == 1.0
    assert EpochSchedule(10, 40).in_steps(100).factor(3_600, cfg) == cfg.finetune_factor


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("budgets") / "one.mcap"
    argv = ["render", "--scenario", "prism-simple", "--scenes", "1", "--views", "4", "--seed", "2", "--no-demos"]
    assert scenarios([*argv, "--out", str(path)]) == 0
    return path


def test_a_branch_of_the_trunk_is_the_plain_run_of_its_budget(scene_file, tmp_path):
    """Warm-up over half and the drop at three quarters of a 4-epoch run (so both show in a few steps)."""
    preset = get_preset("tiny")
    train = dataclasses.replace(preset.nerf_train, warmup_fraction=0.5, finetune_fraction=0.75, log_every=1)
    preset = dataclasses.replace(preset, nerf_train=train)
    budget = 4
    plain = train_run([scene_file], 1, preset, tmp_path / "plain", epochs=budget, seed=3, epoch_checkpoints=True)
    per_epoch = json.loads((tmp_path / "plain" / "config.json").read_text())["steps_per_epoch"]
    at = branch_round(budget, budget, [per_epoch], train)
    assert 0 < at < budget  # a branch that shares epochs with the trunk and has its own after them
    trunk_schedule = EpochSchedule(budget, None)
    args = ([scene_file], 1, preset)
    train_run(*args, tmp_path / "trunk", epochs=budget + 1, seed=3, epoch_checkpoints=True, schedule=trunk_schedule)
    branch = branch_local_run(tmp_path / "trunk", tmp_path / "branch", at, budget, budget)
    final = train_run(
        *args, branch, epochs=budget, resume=True, epoch_checkpoints=True, schedule=EpochSchedule(budget, budget)
    )
    a, _ = load_backbone(plain)
    b, _ = load_backbone(final)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), f"{k} differs between the branch and the plain run"
    undropped, _ = load_backbone(tmp_path / "trunk" / "checkpoints" / f"step-{budget * per_epoch:07d}.safetensors")
    key = "fine.input.weight"  # the trunk at the budget's length had no drop: another model
    assert not torch.equal(undropped.state_dict()[key], a.state_dict()[key])
    lines = [json.loads(x) for x in (branch / "metrics.jsonl").read_text().splitlines()]
    plain_lines = [json.loads(x) for x in (tmp_path / "plain" / "metrics.jsonl").read_text().splitlines()]
    factors = [x["lr_factor"] for x in plain_lines]
    assert [x["lr_factor"] for x in lines] == factors  # warm-up and drop where the plain run has them
    assert factors[0] < 1.0 and factors[-1] == train.finetune_factor
