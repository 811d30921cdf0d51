"""The membership-inference attack (shared/nerf/membership.py, `fedgrasp membership`): its AUC against
the analytic value for two normal loss distributions, the chance level when both groups are drawn
alike, swapping the groups, and the command on a real backbone and datasets."""

from __future__ import annotations

import json
from math import sqrt

import numpy as np
import pytest
import torch
from scipy.stats import norm

from shared.commands import main as fedgrasp
from shared.config.presets import get_preset
from shared.nerf.checkpoints import save_backbone
from shared.nerf.membership import ImageLoss, attack, auc
from shared.nerf.model import MVNeRF


def _losses(rng, mean: float, scenes: int, views: int = 6) -> list[ImageLoss]:
    return [ImageLoss(s, v, float(rng.normal(mean, 1.0))) for s in range(scenes) for v in range(views)]


def test_the_auc_is_the_analytic_one_for_two_normal_loss_distributions():
    rng = np.random.default_rng(0)
    members, non_members = rng.normal(0.0, 1.0, 20_000), rng.normal(1.0, 1.0, 20_000)
    assert auc(members, non_members) == pytest.approx(norm.cdf(1.0 / sqrt(2)), abs=0.01)  # 0.760
    assert auc(members, members.copy()) == pytest.approx(0.5)  # ties count half


def test_groups_drawn_alike_give_chance_and_a_leak_is_seen_with_its_interval():
    rng = np.random.default_rng(1)
    alike = attack(_losses(rng, 0.0, 20), _losses(rng, 0.0, 20))
    assert alike["low"] < 0.5 < alike["high"] and alike["members"]["scenes"] == 20
    leak = attack(_losses(rng, 0.0, 20), _losses(rng, 1.0, 20))
    assert 0.5 < leak["low"] < leak["auc"] < leak["high"]  # the analytic 0.76 is checked on 20,000 draws above
    swapped = attack(_losses(np.random.default_rng(2), 1.0, 5), _losses(np.random.default_rng(3), 0.0, 5))
    same = attack(_losses(np.random.default_rng(3), 0.0, 5), _losses(np.random.default_rng(2), 1.0, 5))
    assert swapped["auc"] == pytest.approx(1 - same["auc"])


def test_the_command_on_a_backbone_and_two_datasets(tmp_path, datasets, capsys):
    torch.manual_seed(0)
    checkpoint = save_backbone(tmp_path / "model", MVNeRF(get_preset("tiny").nerf), {"step": 0, "views": 1})
    out = tmp_path / "mia.json"
    data = datasets["prism-simple"]  # 4 scenes: the first two as members, the same file as "non-members"
    args = ["membership", "--checkpoint", str(checkpoint), "--members", str(data), "--non-members", str(data)]
    assert fedgrasp([*args, "--scenes", "2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["auc"] == pytest.approx(0.5)  # the same images on both sides: nothing to tell apart
    assert result["members"]["images"] == result["non_members"]["images"] == 2 * 3
    assert [x["mse"] for x in result["losses"]["members"]] == [x["mse"] for x in result["losses"]["non_members"]]
    assert all(0 < x["mse"] < 1 for x in result["losses"]["members"])
    assert "membership: AUC 0.500" in capsys.readouterr().err
    assert fedgrasp([*args, "--scenes", "9", "--out", str(out)]) == 2
    assert "holds 4 scenes; the attack asks for 9" in capsys.readouterr().err
    assert fedgrasp([*args[:-1], str(tmp_path / "none.mcap"), "--out", str(out)]) == 2
    assert "--non-members: dataset not found" in capsys.readouterr().err
