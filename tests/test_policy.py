"""The implicit policy against analytic values whose optimum and dynamics are known."""

from __future__ import annotations

import math
import os

import pytest
import torch

from shared.base.errors import UserError
from shared.config.policy import PolicyConfig, load_policy_config, save_policy_config
from shared.geometry.workspace import Workspace
from shared.grasp.policy import PolicyStep, RankedGrasps, fuse_views, optimise
from shared.grasp.poses import axis_angle_to_quat, uniform_poses

P_STAR = torch.tensor([0.05, -0.03, 0.12])
Q_STAR = axis_angle_to_quat(torch.tensor([0.3, -0.8, 0.5]))
BOX = Workspace()


def peak(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """A smooth peak at (P_STAR, +-Q_STAR); like the real model it sees only the rotation, not |q|."""
    q = q / q.norm(dim=-1, keepdim=True)
    return -((p - P_STAR) ** 2).sum(-1) / 0.05**2 + (q @ Q_STAR) ** 2


def angle_deg(q: torch.Tensor, r: torch.Tensor) -> float:
    return math.degrees(2 * math.acos(min(1.0, abs(float(q @ r)))))


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_defaults_are_the_thesis_values():
    assert PolicyConfig().to_dict() == {
        "candidates": 8000,
        "steps": 32,
        "lr_t": 0.01,
        "decay_t": 0.93,
        "lr_r": 0.98,
        "decay_r": 0.95,
        "batch": 2048,
        "prune_every": 0,  # no pruning: beyond the thesis, off by default
        "prune_keep": 0.5,
        "prune_min": 16,
    }


def test_converges_to_the_peak_with_the_thesis_schedule():
    result = optimise(peak, BOX, PolicyConfig(candidates=500), gen(0))
    assert float((result.positions[0] - P_STAR).norm()) < 0.003
    assert angle_deg(result.quaternions[0], Q_STAR) < 2.0
    # Without the ascent the best of the same random candidates is far off.
    start = optimise(peak, BOX, PolicyConfig(candidates=500, steps=0), gen(0))
    assert float((start.positions[0] - P_STAR).norm()) > 0.01 or angle_deg(start.quaternions[0], Q_STAR) > 10


def test_ranking_is_descending_and_values_match_the_poses():
    result = optimise(peak, BOX, PolicyConfig(candidates=200, steps=4), gen(1))
    assert len(result) == 200
    assert torch.all(result.values[:-1] >= result.values[1:])
    assert torch.allclose(peak(result.positions, result.quaternions), result.values, atol=1e-5)
    assert torch.all(result.quaternions[:, 3] >= 0)
    top = result.top(5)
    assert isinstance(top, RankedGrasps) and len(top) == 5
    assert torch.equal(top.positions, result.positions[:5]) and torch.equal(top.values, result.values[:5])
    assert len(result.top(10_000)) == 200


def test_a_candidate_with_a_non_finite_value_or_gradient_stays_put_and_ranks_last():
    """A garbage model (e.g. a backbone under heavy DP noise) must not turn poses into NaN: such a
    candidate keeps its pose and ranks last; the others ascend as they would."""
    start = optimise(peak, BOX, PolicyConfig(candidates=64, steps=0), gen(4))
    bad = start.positions[:, 0] > 0  # where the model is garbage

    def broken(p, q):
        hit = (p[:, None, :] - start.positions[None]).abs().amax(-1).lt(1e-9)  # a bad candidate, not moved
        garbage = torch.where((hit & bad[None]).any(1), torch.nan, 0.0)[:, None].detach()
        return peak(p, q) + (p * garbage).sum(-1)  # NaN value and gradient there, nothing elsewhere

    cfg = PolicyConfig(candidates=64, steps=3)
    initial = (start.positions.clone(), start.quaternions.clone())
    result = optimise(broken, BOX, cfg, gen(4), initial=initial)
    assert torch.isfinite(result.positions).all() and torch.isfinite(result.quaternions).all()
    assert (
        torch.isinf(result.values[-int(bad.sum()) :]).all() and torch.isfinite(result.values[: int((~bad).sum())]).all()
    )
    healthy = optimise(peak, BOX, cfg, gen(4), initial=(start.positions[~bad].clone(), start.quaternions[~bad].clone()))
    assert torch.allclose(result.values[: len(healthy)], healthy.values)


def test_zero_steps_ranks_the_uniform_candidates():
    result = optimise(peak, BOX, PolicyConfig(candidates=64, steps=0), gen(3))
    pos, quat = uniform_poses(64, BOX, gen(3))
    values = peak(pos, quat)
    order = torch.argsort(values, descending=True)
    assert torch.allclose(result.values, values[order])
    assert torch.allclose(result.positions, pos[order])


def test_learning_rates_decay_exponentially_for_both_optimisers():
    cfg = PolicyConfig(candidates=10, steps=12, lr_t=0.02, decay_t=0.8, lr_r=0.5, decay_r=0.9)
    seen: list[PolicyStep] = []
    optimise(peak, BOX, cfg, gen(0), on_step=seen.append)
    assert [s.step for s in seen] == list(range(1, 13))
    for s in seen:
        assert s.lr_t == pytest.approx(0.02 * 0.8**s.step, rel=1e-9)
        assert s.lr_r == pytest.approx(0.5 * 0.9**s.step, rel=1e-9)


def test_step_sizes_follow_the_schedule_under_a_constant_gradient():
    """With a constant gradient, Adam's k-th step moves each parameter by exactly lr0*decay^k along
    the gradient's sign; the quaternion step is then renormalised."""
    c_t = torch.tensor([1.0, -2.0, 0.5])
    c_r = torch.tensor([0.3, -1.0, 2.0, -0.7])
    cfg = PolicyConfig(candidates=6, steps=5, lr_t=0.01, decay_t=0.7, lr_r=0.05, decay_r=0.6)
    box = Workspace((-10.0, -10.0, -10.0), (10.0, 10.0, 10.0))  # never reached: no clamping
    pos, quat = uniform_poses(6, box, gen(4))
    states = [(pos, quat)]
    optimise(
        lambda p, q: p @ c_t + q @ c_r,
        box,
        cfg,
        gen(4),
        on_step=lambda s: states.append((s.positions.clone(), s.quaternions.clone())),
    )
    for k in range(5):
        (p0, q0), (p1, q1) = states[k], states[k + 1]
        assert torch.allclose(p1 - p0, (0.01 * 0.7**k) * torch.sign(c_t).expand(6, 3), atol=1e-6)
        expected = q0 + (0.05 * 0.6**k) * torch.sign(c_r)
        assert torch.allclose(q1, expected / expected.norm(dim=-1, keepdim=True), atol=1e-6)


def test_unit_quaternions_and_positions_in_the_box_after_every_step():
    """A value that pushes every candidate outward and inflates the quaternion."""
    lo, hi = torch.tensor(BOX.lower), torch.tensor(BOX.upper)
    centre = (lo + hi) / 2

    def outward(p, q):
        return ((p - centre) ** 2).sum(-1) * 100 + q.sum(-1) * 10

    seen = []
    cfg = PolicyConfig(candidates=300, steps=10, lr_t=0.1, decay_t=1.0, lr_r=0.5, decay_r=1.0, batch=128)
    result = optimise(outward, BOX, cfg, gen(5), on_step=seen.append)
    assert len(seen) == 10 * 3  # three batches
    for s in seen:
        assert torch.allclose(s.quaternions.norm(dim=-1), torch.ones(len(s.quaternions)), atol=1e-6)
        assert torch.all(s.positions >= lo) and torch.all(s.positions <= hi)
    on_wall = ((result.positions == lo) | (result.positions == hi)).all(-1)
    assert on_wall.float().mean() > 0.9  # the push is real: nearly all end in a corner


def test_same_seed_same_result_different_seed_different():
    cfg = PolicyConfig(candidates=100, steps=5)
    a, b = optimise(peak, BOX, cfg, gen(7)), optimise(peak, BOX, cfg, gen(7))
    assert torch.equal(a.positions, b.positions) and torch.equal(a.quaternions, b.quaternions)
    assert torch.equal(a.values, b.values)
    c = optimise(peak, BOX, cfg, gen(8))
    assert not torch.allclose(a.positions, c.positions)


@pytest.mark.parametrize("batch", [7, 64, 1000])
def test_batch_size_does_not_change_the_result(batch):
    reference = optimise(peak, BOX, PolicyConfig(candidates=150, steps=6, batch=150), gen(9))
    result = optimise(peak, BOX, PolicyConfig(candidates=150, steps=6, batch=batch), gen(9))
    assert torch.allclose(result.positions, reference.positions, atol=1e-6)
    assert torch.allclose(result.quaternions, reference.quaternions, atol=1e-6)
    assert torch.allclose(result.values, reference.values, atol=1e-5)


def test_optimise_runs_inside_no_grad_and_leaves_model_parameters_alone():
    weight = torch.nn.Parameter(torch.tensor(2.0))
    with torch.no_grad():
        result = optimise(lambda p, q: weight * peak(p, q), BOX, PolicyConfig(candidates=20, steps=3), gen(0))
    assert len(result) == 20 and weight.grad is None


def test_value_fn_must_return_one_differentiable_value_per_candidate():
    with pytest.raises(ValueError, match="shape"):
        optimise(lambda p, q: p.sum(-1, keepdim=True), BOX, PolicyConfig(candidates=4, steps=1), gen(0))
    with pytest.raises(ValueError, match="differentiabl"):
        optimise(lambda p, q: torch.zeros(len(p)), BOX, PolicyConfig(candidates=4, steps=1), gen(0))


def test_fuse_views_sums_values_and_gradients():
    fns = [lambda p, q: p[:, 0] * 2, lambda p, q: q[:, 3] ** 2, lambda p, q: (p * q[:, :3]).sum(-1)]
    pos, quat = uniform_poses(16, BOX, gen(2))
    pos.requires_grad_(True)
    fused = fuse_views(fns)(pos, quat)
    assert torch.allclose(fused, sum(f(pos, quat) for f in fns))
    (g,) = torch.autograd.grad(fused.sum(), [pos])
    assert torch.allclose(g[:, 0], 2 + quat[:, 0]) and torch.allclose(g[:, 1:], quat[:, 1:3])
    with pytest.raises(ValueError):
        fuse_views([])


def test_config_toml_round_trip(tmp_path):
    cfg = PolicyConfig(candidates=123, steps=9, lr_t=0.25, decay_t=0.5, lr_r=1.5, decay_r=1.0, batch=17)
    path = tmp_path / "sub" / "policy.toml"
    save_policy_config(cfg, path)
    assert load_policy_config(path) == cfg
    save_policy_config(PolicyConfig(), path)  # replaces, leaves no temporary file behind
    assert load_policy_config(path) == PolicyConfig()
    assert os.listdir(path.parent) == ["policy.toml"]
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg


def test_config_missing_keys_keep_defaults_and_ints_become_floats(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("steps = 8\nlr_t = 0\n")
    cfg = load_policy_config(path)
    assert cfg == PolicyConfig(steps=8, lr_t=0.0) and isinstance(cfg.lr_t, float)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("stepz = 3\n", ["unknown key", "stepz", "candidates", "decay_r", "batch"]),
        ("steps = 'many'\n", ["steps", "integer"]),
        ("steps = 3.5\n", ["steps", "integer"]),
        ("candidates = true\n", ["candidates", "integer"]),
        ("lr_t = 'fast'\n", ["lr_t", "number"]),
        ("lr_t = nan\n", ["lr_t", "finite"]),
        ("steps = -1\n", ["steps", ">= 0"]),
        ("batch = 0\n", ["batch", ">= 1"]),
        ("decay_r = 1.5\n", ["decay_r", "[0.0, 1.0]"]),
        ("lr_r = -0.1\n", ["lr_r", ">= 0"]),
        ("steps = \n", ["not valid TOML"]),
        ("[policy]\nsteps = 3\n", ["unknown key", "policy"]),
    ],
)
def test_config_errors_are_one_line_user_errors(tmp_path, text, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UserError) as e:
        load_policy_config(path)
    message = str(e.value)
    assert "\n" not in message and str(path) in message
    for word in words:
        assert word in message


def test_config_missing_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_policy_config(tmp_path / "nope.toml")


@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="CPU/CUDA agreement of the policy can only be checked where a CUDA device exists",
)
def test_cuda_matches_cpu_for_the_same_seed():
    cfg = PolicyConfig(candidates=200, steps=8)
    cpu = optimise(peak, BOX, cfg, gen(11))

    def peak_cuda(p, q):
        q = q / q.norm(dim=-1, keepdim=True)
        return -((p - P_STAR.to(p.device)) ** 2).sum(-1) / 0.05**2 + (q @ Q_STAR.to(q.device)) ** 2

    gpu = optimise(peak_cuda, BOX, cfg, gen(11), device="cuda")
    assert gpu.positions.device.type == "cuda"
    assert torch.allclose(gpu.values.cpu(), cpu.values, atol=1e-3)  # sorted values: robust to near-ties
    assert torch.allclose(gpu.positions[0].cpu(), cpu.positions[0], atol=1e-3)


def test_thesis_policies_ship_as_files_and_load_by_name_over_the_presets_candidates():
    from shared.config.policy import THESIS_POLICIES, policy_path, tuned_policy_name

    table_4_2 = {  # steps, lr_t, gamma_t, lr_r, gamma_r as printed in the thesis
        "default": (32, 0.01, 0.93, 0.98, 0.95),
        "base-grasp-1v": (27, 0.020, 0.47, 1.08, 0.76),
        "mvnerf-grasp-1v": (21, 0.020, 0.86, 0.77, 0.92),
        "mvnerf-dgrasp-1v": (29, 0.025, 0.90, 1.50, 0.62),
        "base-grasp-3v": (26, 0.060, 0.44, 1.39, 0.87),
        "mvnerf-grasp-3v": (27, 0.0028, 0.95, 1.28, 0.93),
        "mvnerf-dgrasp-3v": (31, 0.267, 0.682, 1.284, 0.985),
    }
    assert set(THESIS_POLICIES) == set(table_4_2)
    base = PolicyConfig(candidates=64, steps=8, batch=64)
    for name, (steps, lr_t, decay_t, lr_r, decay_r) in table_4_2.items():
        assert policy_path(name).is_file()
        cfg = load_policy_config(name, base)
        assert (cfg.steps, cfg.lr_t, cfg.decay_t, cfg.lr_r, cfg.decay_r) == (steps, lr_t, decay_t, lr_r, decay_r)
        assert (cfg.candidates, cfg.batch) == (64, 64)
    assert load_policy_config("default") == PolicyConfig()  # the thesis's untuned policy is our default
    assert tuned_policy_name("dgrasp", 1) == "mvnerf-dgrasp-1v" and tuned_policy_name("base", 3) == "base-grasp-3v"
    with pytest.raises(UserError, match="not found"):
        load_policy_config("mvnerf-dgrasp-2v")
