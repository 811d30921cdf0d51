"""Budgets by branching (`shared.studies.budgets`): the branch point of each budget, and a branch of
a trunk that equals the plain run of its budget, weights and optimiser state included."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from scenarios.cli import main as scenarios
from shared.base.errors import UserError
from shared.config.nerf import TrainConfig
from shared.config.presets import get_preset
from shared.nerf.backbone_run import train_run
from shared.nerf.checkpoints import load_backbone
from shared.nerf.schedule import EpochSchedule, Schedule, lr_factor
from shared.studies.budgets import branch_federated_run, branch_local_run, branch_round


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


def test_a_sites_branched_rounds_are_the_plain_federations_rounds(scene_file):
    """A federation's sites start their optimiser afresh each round, so a branch needs only the global
    weights of its branch round: one site (FedAvg of one is its update), 10 rounds, branched at 9."""
    from shared.federation.packing import Layout
    from shared.nerf.model import MVNeRF
    from shared.nerf.site_round import SiteRounds

    preset = get_preset("tiny")
    torch.manual_seed(0)
    start = MVNeRF(preset.nerf).state_dict()
    packed0 = Layout.of(start).pack(start)
    budget = 10

    def rounds(packed, first, last, rounds_of_run, schedule):
        site = SiteRounds(device=torch.device("cpu"))
        for r in range(first, last + 1):
            update = site.train(
                packed, preset, [scene_file], views=1, seed=5, global_round=r, rounds=rounds_of_run, schedule=schedule
            )
            packed = update.layout.pack(update.state)
        return packed, update.result.steps

    plain, per_round = rounds(packed0, 1, budget, budget, None)
    at = branch_round(budget, budget, [per_round], preset.nerf_train)
    assert at == 9
    trunk, _ = rounds(packed0, 1, at, budget + 5, EpochSchedule(budget, None))
    branched, _ = rounds(trunk, at + 1, budget, budget, EpochSchedule(budget, budget))
    undropped, _ = rounds(trunk, at + 1, budget, budget + 5, EpochSchedule(budget, None))
    for k in plain:
        assert np.array_equal(plain[k], branched[k]), k
    assert not np.array_equal(plain["float32"], undropped["float32"])  # the drop made the difference


def test_a_federated_branch_is_a_run_the_server_resumes_at_its_branch_round(tmp_path):
    from server.resume import resume_point
    from shared.engine.checkpoint import save_checkpoint
    from shared.federation.settings import RunSettings

    trunk = tmp_path / "trunk"
    (trunk / "rounds").mkdir(parents=True)
    settings = RunSettings(name="fed", rounds=12, warmup_rounds=10, decay_rounds=-1)
    (trunk / "federation.json").write_text(settings.to_json())
    lines = []
    for r in range(13):
        save_checkpoint(trunk / "rounds" / f"round-{r:04d}", {"w": torch.full((2,), float(r))}, {"round": r})
        lines.append(json.dumps({"round": r, "loss": 1.0 / (r + 1)}))
    (trunk / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    branch = tmp_path / "fed-b10"
    assert branch_federated_run(trunk, branch, 9, 10) == branch
    got = RunSettings.from_json((branch / "federation.json").read_text())
    assert (got.rounds, got.warmup_rounds, got.decay_rounds) == (10, 10, 10)
    point = resume_point(branch)
    assert point.round == 9 and point.checkpoint == branch / "rounds" / "round-0009.safetensors"
    assert [json.loads(x)["round"] for x in (branch / "metrics.jsonl").read_text().splitlines()] == list(range(10))
    assert not (tmp_path / "fed-b10.partial").exists()
    with pytest.raises(UserError, match="round 13"):
        branch_federated_run(trunk, tmp_path / "fed-b14", 13, 14)
