"""Pose loss, negatives, trajectory loss, and the fast (J as data) vs naive grad_a Q."""

import math

import pytest
import torch
import torch.nn.functional as F
from synthetic import tiny_scene

from shared.config.presets import get_preset
from shared.geometry.workspace import Workspace
from shared.grasp.embedding import support_embeddings
from shared.grasp.gradients import (
    bilinear_grid_sample,
    embedding_jacobian,
    naive_value_and_pose_gradient,
    value_and_pose_gradient,
)
from shared.grasp.losses import (
    pose_loss,
    pose_negatives,
    trajectory_loss,
    trajectory_samples,
)
from shared.grasp.poses import (
    perturbed_poses,
    quat_multiply,
    random_quaternions,
    uniform_poses,
)
from shared.grasp.readout import GraspValueReadout, ReadoutConfig
from shared.grasp.spd import decompose
from shared.nerf.model import MVNeRF

DT = torch.float64
BOX = Workspace()


def quat_angle(a, b):
    return 2 * torch.acos((a * b).sum(-1).abs().clamp(max=1.0))


# ---------------------------------------------------------------- pose loss and negatives


def test_pose_loss_is_kl_to_the_one_hot_label():
    values = torch.randn(5, 192, dtype=DT, generator=torch.Generator().manual_seed(0))
    r = values.exp() / values.exp().sum(-1, keepdim=True)
    p = torch.zeros_like(r)
    p[:, 0] = 1.0
    kl = torch.where(p > 0, p * torch.log(p / r), torch.zeros_like(r)).sum(-1)  # 0 log 0 = 0
    assert torch.allclose(pose_loss(values), kl.mean())
    confident = torch.zeros(1, 4, dtype=DT)
    confident[0, 0] = 50.0
    assert pose_loss(confident) < 1e-15 and pose_loss(torch.zeros(1, 4, dtype=DT)) == pytest.approx(math.log(4))


def test_negatives_counts_workspace_and_nearness():
    gen = torch.Generator().manual_seed(1)
    pos, quat = uniform_poses(8, BOX, gen, dtype=DT)
    neg_p, neg_q = pose_negatives(pos, quat, BOX, generator=gen)
    assert neg_p.shape == (8, 191, 3) and neg_q.shape == (8, 191, 4)
    assert torch.allclose(neg_q.norm(dim=-1), torch.ones(8, 191, dtype=DT))
    lo, hi = BOX.tensors(neg_p)
    assert torch.all(neg_p >= lo) and torch.all(neg_p <= hi)
    dist = (neg_p - pos[:, None]).norm(dim=-1)
    angle = quat_angle(neg_q, quat[:, None])
    near, far = slice(0, 24), slice(24, 191)
    # 2 cm / 15 deg per axis: 6 sigma bounds, and clearly nearer than the uniform ones
    assert dist[:, near].max() < 6 * 0.02 * math.sqrt(3) and angle[:, near].max() < math.radians(6 * 15 * math.sqrt(3))
    assert dist[:, near].mean() < 0.05 < dist[:, far].mean()
    assert angle[:, near].mean() < math.radians(40) < angle[:, far].mean()
    few_p, few_q = pose_negatives(pos, quat, BOX, total=10, near=3, generator=gen)
    assert few_p.shape == (8, 10, 3) and few_q.shape == (8, 10, 4)


def toy_embed_fn(width=6, seed=0, dtype=DT):
    """A smooth, row-wise stand-in for the backbone: tanh of linear maps of the SPD queries."""
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(3, 4 * width, generator=gen, dtype=dtype) * 8
    B = torch.randn(3, 4 * width, generator=gen, dtype=dtype)

    def embed(position, quaternion):
        points, dirs = decompose(position, quaternion)
        return torch.tanh(points @ A + dirs @ B).unflatten(-1, (4, width))

    return embed


def test_pose_loss_training_raises_the_positive_probability():
    gen = torch.Generator().manual_seed(2)
    embed = toy_embed_fn(dtype=torch.float32)
    pos, quat = uniform_poses(2, BOX, gen)
    neg_p, neg_q = pose_negatives(pos, quat, BOX, generator=gen)
    all_p, all_q = torch.cat([pos[:, None], neg_p], 1), torch.cat([quat[:, None], neg_q], 1)
    emb = embed(all_p, all_q)  # (2, 192, 42, 4, 6)
    torch.manual_seed(0)
    readout = GraspValueReadout(ReadoutConfig(), embed_width=6)
    opt = torch.optim.Adam(readout.parameters(), lr=1e-3)
    before = readout(emb).softmax(-1)[:, 0].detach()
    for _ in range(15):
        opt.zero_grad()
        pose_loss(readout(emb)).backward()
        opt.step()
    after = readout(emb).softmax(-1)[:, 0].detach()
    assert torch.all(after > 3 * before)


# ---------------------------------------------------------------- trajectory windows, samples, loss


def test_trajectory_samples_targets():
    gen = torch.Generator().manual_seed(4)
    pos, quat = uniform_poses(6, BOX, gen, dtype=DT)
    cur = torch.cat([pos, quat], -1)
    nxt_p, nxt_q = perturbed_poses(pos, quat, 1, 0.01, 0.1, gen)
    nxt = torch.cat([nxt_p[:, 0], -nxt_q[:, 0]], -1)  # stored in the other hemisphere: the same rotation
    s = trajectory_samples(cur, nxt, n=32, generator=gen)
    assert s.position.shape == (6, 32, 3) and s.quaternion.shape == (6, 32, 4)
    assert s.step_position.shape == (6, 32, 3) and s.step_quaternion.shape == (6, 32, 4)
    assert torch.allclose(s.position + s.step_position, nxt[:, None, :3].expand(6, 32, 3))
    target = s.quaternion + s.step_quaternion  # a_r + step = a_{t+1}'s quaternion in a_r's hemisphere
    assert torch.allclose(target.abs(), nxt[:, None, 3:].abs().expand(6, 32, 4))
    assert torch.all((target * s.quaternion).sum(-1) > 0)
    # no perturbation: a_r = a_t, and the step is the plain difference to the next pose
    s0 = trajectory_samples(cur, nxt, n=2, translation=0.0, rotation=0.0, generator=gen)
    assert torch.allclose(s0.position, pos[:, None].expand(6, 2, 3))
    assert torch.allclose(s0.step_quaternion, (nxt_q - quat[:, None]).expand(6, 2, 4))


def test_trajectory_loss_is_minimal_and_flat_when_aligned():
    gen = torch.Generator().manual_seed(5)
    step_p, step_q = torch.randn(10, 3, dtype=DT, generator=gen), torch.randn(10, 4, dtype=DT, generator=gen)
    gp = (3.0 * step_p).requires_grad_(True)
    gq = (0.5 * step_q).requires_grad_(True)
    loss = trajectory_loss(gp, gq, step_p, step_q)  # 10 samples of one pose pair, summed
    assert loss.item() == pytest.approx(-20.0)
    dp, dq = torch.autograd.grad(loss, (gp, gq))
    assert dp.abs().max() < 1e-12 and dq.abs().max() < 1e-12
    assert trajectory_loss(-step_p, -step_q, step_p, step_q).item() == pytest.approx(20.0)
    other_p = torch.randn(10, 3, dtype=DT, generator=gen).requires_grad_(True)
    loss = trajectory_loss(other_p, gq, step_p, step_q)
    assert loss.item() > -20.0 + 1e-3
    assert torch.autograd.grad(loss, other_p)[0].abs().max() > 1e-3


def test_trajectory_loss_sums_over_a_pairs_perturbed_poses_as_eq_4_3():
    gen = torch.Generator().manual_seed(6)
    B, pairs, n = 3, 6, 5
    step_p, step_q = (
        torch.randn(B, pairs, n, 3, dtype=DT, generator=gen),
        torch.randn(B, pairs, n, 4, dtype=DT, generator=gen),
    )
    grad_p, grad_q = torch.randn_like(step_p), torch.randn_like(step_q)
    cos = torch.nn.functional.cosine_similarity
    by_hand = sum(  # eq. 4.3 written out: per pair, the sum over its perturbed poses; pairs and batch averaged
        -sum(
            float(cos(grad_p[b, t, r], step_p[b, t, r], 0) + cos(grad_q[b, t, r], step_q[b, t, r], 0)) for r in range(n)
        )
        for b in range(B)
        for t in range(pairs)
    ) / (B * pairs)
    assert trajectory_loss(grad_p, grad_q, step_p, step_q).item() == pytest.approx(by_hand)
    aligned = trajectory_loss(step_p, step_q, step_p, step_q)
    assert aligned.item() == pytest.approx(-2.0 * n)
    # more perturbed poses per pair weigh more; more pairs or batch elements do not
    assert trajectory_loss(*(x.repeat(1, 1, 2, 1) for x in (step_p, step_q, step_p, step_q))).item() == pytest.approx(
        -4.0 * n
    )
    assert trajectory_loss(*(x.repeat(2, 3, 1, 1) for x in (step_p, step_q, step_p, step_q))).item() == pytest.approx(
        -2.0 * n
    )


# ---------------------------------------------------------------- grad_a Q: J, fast vs naive, weight gradients


def tiny_model_embed_fn(B=1, V=2, H=24, W=32, seed=0):
    torch.manual_seed(seed)
    model = MVNeRF(get_preset("tiny").nerf).to(DT).eval().requires_grad_(False)
    sources = model.encode(*tiny_scene(B, V, H, W, seed))
    return model.cfg.field.width, lambda p, q: support_embeddings(model, sources, p, q)


@pytest.fixture(scope="module")
def tiny():
    return tiny_model_embed_fn()


def pose_batch(shape, seed):
    gen = torch.Generator().manual_seed(seed)
    n = math.prod(shape)
    p, q = uniform_poses(n, BOX, gen, dtype=DT)
    steps = torch.randn(n, 7, dtype=DT, generator=gen)
    return (
        p.reshape(*shape, 3),
        q.reshape(*shape, 4),
        steps[:, :3].reshape(*shape, 3),
        steps[:, 3:].reshape(*shape, 4),
    )


def test_bilinear_grid_sample_matches_grid_sample():
    gen = torch.Generator().manual_seed(6)
    image = torch.randn(2, 3, 5, 7, dtype=DT, generator=gen, requires_grad=True)
    grid = (torch.rand(2, 4, 6, 2, dtype=DT, generator=gen) * 2.6 - 1.3).requires_grad_(True)  # some outside
    for padding in ("zeros", "border"):
        for align in (False, True):
            a = F.grid_sample(image, grid, "bilinear", padding, align)
            b = bilinear_grid_sample(image, grid, padding, align)
            assert torch.allclose(a, b, atol=1e-12)
            w = torch.randn_like(a)
            ga, gb = (
                torch.autograd.grad((a * w).sum(), (image, grid)),
                torch.autograd.grad((b * w).sum(), (image, grid)),
            )
            assert all(torch.allclose(x, y, atol=1e-12) for x, y in zip(ga, gb))


def test_forward_mode_jacobian_matches_finite_differences(tiny):
    _, embed = tiny
    p, q, _, _ = pose_batch((1, 2), seed=7)
    E, J = embedding_jacobian(embed, p, q)
    assert J.shape == (7,) + E.shape
    pose = torch.cat([p, q], -1)
    eps = 1e-7  # small enough not to step over the field's ReLU kinks at these poses
    for k in range(7):
        d = torch.zeros_like(pose)
        d[..., k] = eps
        plus, minus = pose + d, pose - d
        fd = (embed(plus[..., :3], plus[..., 3:]) - embed(minus[..., :3], minus[..., 3:])) / (2 * eps)
        assert torch.allclose(J[k], fd, atol=1e-6 * (1 + fd.abs().max())), k
    _, J2 = embedding_jacobian(embed, p, q, method="double_vjp")
    assert torch.allclose(J, J2, atol=1e-10)


def readout_for(width, seed=0):
    torch.manual_seed(seed)
    return GraspValueReadout(ReadoutConfig(), embed_width=width).to(DT)


def fast_trajectory_loss(readout, E, J, step_p, step_q):
    _, gp, gq = value_and_pose_gradient(readout, E, J, create_graph=True)
    return trajectory_loss(gp, gq, step_p, step_q)


def check_weight_gradient_by_finite_differences(readout, embed, p, q, step_p, step_q):
    E, J = embedding_jacobian(embed, p, q)
    params = list(readout.parameters())
    grads = torch.autograd.grad(fast_trajectory_loss(readout, E, J, step_p, step_q), params, materialize_grads=True)
    gen = torch.Generator().manual_seed(11)
    direction = [torch.randn(x.shape, dtype=DT, generator=gen) for x in params]
    analytic = sum((g * d).sum() for g, d in zip(grads, direction))
    eps, values = 1e-6, []
    with torch.no_grad():
        for sign in (1, -1):
            for x, d in zip(params, direction):
                x.add_(sign * eps * d)
            values.append(fast_trajectory_loss(readout, E, J, step_p, step_q))
            for x, d in zip(params, direction):
                x.sub_(sign * eps * d)
    numeric = (values[0] - values[1]) / (2 * eps)
    assert abs(analytic) > 1e-4
    assert analytic.item() == pytest.approx(numeric.item(), rel=1e-6, abs=1e-9)


def test_trajectory_loss_weight_gradient_matches_finite_differences_toy():
    p, q, sp, sq = pose_batch((12,), seed=8)
    check_weight_gradient_by_finite_differences(readout_for(6), toy_embed_fn(), p, q, sp, sq)


def test_trajectory_loss_weight_gradient_matches_finite_differences_mvnerf(tiny):
    width, embed = tiny
    p, q, sp, sq = pose_batch((1, 4), seed=9)
    check_weight_gradient_by_finite_differences(readout_for(width), embed, p, q, sp, sq)


def test_fast_path_equals_naive_create_graph_path(tiny):
    width, embed = tiny
    readout = readout_for(width, seed=1)
    p, q, sp, sq = pose_batch((1, 5), seed=10)
    params = list(readout.parameters())
    Q, gp, gq = value_and_pose_gradient(readout, *embedding_jacobian(embed, p, q), create_graph=True)
    Qn, gpn, gqn = naive_value_and_pose_gradient(readout, embed, p, q, create_graph=True)
    assert torch.allclose(Q, Qn, atol=1e-12)
    assert torch.allclose(gp, gpn, atol=1e-10) and torch.allclose(gq, gqn, atol=1e-10)
    assert gp.abs().max() > 1e-6 and gq.abs().max() > 1e-6
    assert torch.allclose((gq * q).sum(-1), torch.zeros(1, 5, dtype=DT), atol=1e-10)  # SPD normalises q
    fast = torch.autograd.grad(trajectory_loss(gp, gq, sp, sq), params, materialize_grads=True)
    naive = torch.autograd.grad(trajectory_loss(gpn, gqn, sp, sq), params, materialize_grads=True)
    assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(fast, naive))
    assert max(a.abs().max() for a in fast) > 1e-4


def test_pose_gradient_is_equivariant_to_quaternion_sign(tiny):
    width, embed = tiny
    readout = readout_for(width, seed=2)
    p, q, _, _ = pose_batch((1, 3), seed=12)
    Q, gp, gq = value_and_pose_gradient(readout, *embedding_jacobian(embed, p, q), create_graph=False)
    Q2, gp2, gq2 = value_and_pose_gradient(readout, *embedding_jacobian(embed, p, -q), create_graph=False)
    assert torch.allclose(Q, Q2) and torch.allclose(gp, gp2) and torch.allclose(gq, -gq2)
    rq = quat_multiply(random_quaternions(3, torch.Generator().manual_seed(0), DT), q[0])[None]
    assert not torch.allclose(value_and_pose_gradient(readout, *embedding_jacobian(embed, p, rq), False)[0], Q)
