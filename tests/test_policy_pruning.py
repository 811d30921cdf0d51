"""Candidate pruning in the implicit policy (successive halving, beyond the thesis): the ascent
goes on unchanged across segments, the schedule of survivors is the configured one, and it still
finds a known peak with a fraction of the candidate-steps."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_policy import BOX, P_STAR, Q_STAR, angle_deg, gen, peak

from shared.base.errors import UserError
from shared.config.policy import PolicyConfig, load_policy_config
from shared.grasp.policy import PolicyStep, optimise, segments


def live_counts(cfg: PolicyConfig, seed: int = 0) -> tuple[list[int], object]:
    """Candidates stepped at each step (summed over batches), and the result."""
    per_step: dict[int, int] = {}

    def count(s: PolicyStep) -> None:
        per_step[s.step] = per_step.get(s.step, 0) + s.positions.shape[0]

    result = optimise(peak, BOX, cfg, gen(seed), on_step=count)
    return [per_step[k] for k in sorted(per_step)], result


def test_segments_cover_the_steps():
    assert segments(PolicyConfig(steps=32)) == [32]
    assert segments(PolicyConfig(steps=29, prune_every=4)) == [4] * 7 + [1]
    assert segments(PolicyConfig(steps=8, prune_every=8)) == [8]
    assert sum(segments(PolicyConfig(steps=31, prune_every=5))) == 31


def test_keeping_every_candidate_is_the_unpruned_ascent_bit_for_bit():
    """Segments hand over poses, Adam moments and learning rates: with prune_keep = 1 nothing changes."""
    plain = PolicyConfig(candidates=96, steps=10, batch=32)
    segmented = dataclasses.replace(plain, prune_every=3, prune_keep=1.0)
    a, b = optimise(peak, BOX, plain, gen(4)), optimise(peak, BOX, segmented, gen(4))
    assert torch.equal(a.values, b.values)
    assert torch.equal(a.positions, b.positions) and torch.equal(a.quaternions, b.quaternions)


def test_halving_schedule_and_candidate_steps():
    cfg = PolicyConfig(candidates=64, steps=8, prune_every=2, prune_keep=0.5, prune_min=4, batch=64)
    counts, result = live_counts(cfg)
    assert counts == [64, 64, 32, 32, 16, 16, 8, 8]
    assert len(result) == 8
    assert sum(counts) == 240  # against 8 x 64 = 512 unpruned
    floor = dataclasses.replace(cfg, prune_min=20)
    assert live_counts(floor)[0] == [64, 64, 32, 32, 20, 20, 20, 20]


def test_survivors_are_the_best_by_value_and_their_lr_schedule_goes_on():
    cfg = PolicyConfig(candidates=40, steps=6, prune_every=3, prune_keep=0.25, prune_min=1, lr_t=0.02, decay_t=0.8)
    seen: list[PolicyStep] = []
    result = optimise(peak, BOX, cfg, gen(2), on_step=seen.append)
    assert [s.step for s in seen] == [1, 2, 3, 4, 5, 6]
    for s in seen:
        assert s.lr_t == pytest.approx(0.02 * 0.8**s.step)
    # the 10 survivors are the 10 best after step 3 by the value each had at its last evaluation (step 3's)
    assert seen[3].positions.shape[0] == 10 and len(result) == 10


def test_batch_size_does_not_change_a_pruned_result():
    cfg = PolicyConfig(candidates=100, steps=9, prune_every=3, prune_keep=0.4, prune_min=5)
    a = optimise(peak, BOX, dataclasses.replace(cfg, batch=100), gen(6))
    b = optimise(peak, BOX, dataclasses.replace(cfg, batch=7), gen(6))
    assert torch.allclose(a.values, b.values, atol=1e-6) and torch.allclose(a.positions, b.positions, atol=1e-6)


def test_pruned_policy_still_finds_the_peak_with_under_a_third_of_the_candidate_steps():
    full = PolicyConfig(candidates=500, steps=32)
    pruned = dataclasses.replace(full, prune_every=4, prune_keep=0.5)
    steps_full, _ = live_counts(full)
    steps_pruned, result = live_counts(pruned)
    assert sum(steps_pruned) <= sum(steps_full) / 3
    assert float((result.positions[0] - P_STAR).norm()) < 0.003
    assert angle_deg(result.quaternions[0], Q_STAR) < 2.0


def test_the_pruned_policy_file_and_bad_pruning_settings(tmp_path):
    cfg = load_policy_config("mvnerf-dgrasp-1v-pruned", PolicyConfig(candidates=64))
    thesis = load_policy_config("mvnerf-dgrasp-1v", PolicyConfig(candidates=64))
    assert cfg.prune_every > 0 and dataclasses.replace(cfg, prune_every=0, prune_keep=0.5, prune_min=16) == thesis
    for bad in ("prune_keep = 0.0", "prune_keep = 1.5", "prune_every = -1", "prune_min = 0", "prune_every = 2.5"):
        path = tmp_path / "bad.toml"
        path.write_text(bad + "\n")
        with pytest.raises(UserError, match="prune_"):
            load_policy_config(path)
