"""The value step by hand (`shared.grasp.value_gradient.PoseValue`) against autograd through the model.

Truth is autograd through `GraspValueModel.values` in float64 (the same model, weights and views cast
to double): the by-hand float32 values and pose gradients must be within 1e-4 of it (relative to the
largest magnitude), and so must float32 autograd's on all but a few candidates: where a query sits
near a ReLU's kink float32 autograd itself is off by up to 1e-2 (tests below, measured at small on
2 of 512 candidates, each where float64 agrees with the by-hand value to 1e-6).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from shared.config.policy import PolicyConfig
from shared.config.presets import get_preset
from shared.geometry.workspace import Workspace
from shared.grasp.clip_readout import ClipGraspValueReadout
from shared.grasp.model import GraspValueModel, observation_value_fn, summed_values
from shared.grasp.policy import optimise
from shared.grasp.poses import uniform_poses
from shared.grasp.value_gradient import PoseValue, supports
from shared.nerf.field import SourceViews
from shared.nerf.model import MVNeRF


def _model(views: int, seed: int = 0, nerf=None) -> GraspValueModel:
    torch.manual_seed(seed)
    model = GraspValueModel.create(MVNeRF(nerf or get_preset("tiny").nerf), views, "dgrasp")
    # trained readouts are not at their initialisation: spread the weights so that every ELU and ReLU
    # sees both signs and the gradient is not dominated by one path
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.freeze_backbone()
    model.readout.eval()
    return model


def _observation(seed: int = 0, height: int = 60, width: int = 80):
    """Three calibrated views looking down at the workspace from 0.6 m, from three sides (random images)."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(3, 3, height, width, generator=g)
    f = float(width)
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]).expand(3, 3, 3).clone()
    cfw = torch.eye(4).expand(3, 4, 4).clone()
    cfw[:, 1, 1], cfw[:, 2, 2] = -1.0, -1.0  # camera z looks down the world's -z
    cfw[:, 0, 3] = torch.tensor([-0.08, 0.0, 0.08])
    cfw[:, 1, 3] = torch.tensor([0.0, 0.05, -0.03])
    cfw[:, 2, 3] = 0.6
    return images, K, cfw


def _sources(model: GraspValueModel, images, K, cfw) -> SourceViews:
    with torch.no_grad():
        if model.views == 1:
            return model.encode(images[:, None], K[:, None], cfw[:, None])
        return model.encode(images[None], K[None], cfw[None])


def _autograd(model, sources, pos, quat, dtype):
    m = model.to(dtype)
    src = SourceViews(*(t.to(dtype) for t in (sources.features, sources.images, sources.K, sources.camera_from_world)))
    p, q = pos.to(dtype).requires_grad_(True), quat.to(dtype).requires_grad_(True)
    with torch.enable_grad():
        v = summed_values(m, src, p, q, None, None)
        gp, gq = torch.autograd.grad(v.sum(), (p, q))
    model.float()
    return v.detach(), gp, gq


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-12))


@pytest.mark.parametrize("views", [1, 3])
def test_values_and_pose_gradients_match_autograd(views):
    model = _model(views)
    sources = _sources(model, *_observation())
    pos, quat = uniform_poses(96, Workspace(), torch.Generator().manual_seed(1))
    quat = quat * torch.linspace(0.5, 2.0, 96)[:, None]  # the policy's quaternions drift off unit length between steps
    g_pos, g_quat, values = PoseValue(model, sources, rows_per_chunk=1000).value_and_grad(pos, quat)
    v64, gp64, gq64 = _autograd(model, sources, pos, quat, torch.float64)
    assert _rel(values, v64) < 1e-4
    assert _rel(g_pos, gp64) < 1e-4
    assert _rel(g_quat, gq64) < 1e-4
    v32, gp32, gq32 = _autograd(model, sources, pos, quat, torch.float32)
    assert _rel(values, v32) < 1e-4
    # float32 autograd may differ from the truth on a candidate or two: count the candidates, not the worst
    far = ((g_pos - gp32).abs().max(1).values > 1e-4 * gp64.abs().max()).sum()
    assert far <= 2


def test_chunks_do_not_change_the_result():
    model = _model(1, seed=3)
    sources = _sources(model, *_observation(seed=3))
    pos, quat = uniform_poses(50, Workspace(), torch.Generator().manual_seed(4))
    whole = PoseValue(model, sources, rows_per_chunk=10**9).value_and_grad(pos, quat)
    for rows in (126, 1000, 5 * 126 * 7):  # 1 candidate per chunk, 7, 35 (50 is no multiple of either)
        parts = PoseValue(model, sources, rows_per_chunk=rows).value_and_grad(pos, quat)
        for a, b in zip(parts, whole, strict=True):
            assert _rel(a, b) < 1e-5  # matmuls of other sizes round otherwise


def test_queries_behind_a_camera_read_nothing_as_the_field_does():
    """A camera whose frame puts some of the queries behind it: the field zeroes their samples; so must we."""
    model = _model(3, seed=5)
    images, K, cfw = _observation(seed=5)
    cfw[1, 2, 3] = 0.0  # the middle camera at the table's height: about half the queries behind it
    sources = _sources(model, images, K, cfw)
    pos, quat = uniform_poses(64, Workspace(), torch.Generator().manual_seed(6))
    g_pos, g_quat, values = PoseValue(model, sources).value_and_grad(pos, quat)
    v64, gp64, gq64 = _autograd(model, sources, pos, quat, torch.float64)
    assert _rel(values, v64) < 1e-4 and _rel(g_pos, gp64) < 1e-4 and _rel(g_quat, gq64) < 1e-4


def test_no_grad_values_and_autograd_through_the_value():
    model = _model(1, seed=7)
    sources = _sources(model, *_observation(seed=7))
    fn = PoseValue(model, sources)
    pos, quat = uniform_poses(40, Workspace(), torch.Generator().manual_seed(8))
    g_pos, g_quat, values = fn.value_and_grad(pos, quat)
    with torch.no_grad():
        torch.testing.assert_close(fn(pos, quat), values, rtol=0, atol=1e-6)
    p, q = pos.clone().requires_grad_(True), quat.clone().requires_grad_(True)
    weights = torch.linspace(-1, 1, 40)
    gp, gq = torch.autograd.grad((fn(p, q) * weights).sum(), (p, q))  # the node scales what it computed
    torch.testing.assert_close(gp, weights[:, None] * g_pos)
    torch.testing.assert_close(gq, weights[:, None] * g_quat)


def test_the_policy_ascends_to_the_same_grasps():
    """One step: the same poses. Six: Adam divides by the gradient's running magnitude, so rounding in
    a near-zero gradient becomes a step of full size (the compiled ascent has the same property), and
    the test holds the best value to 1 % of autograd's, with and without pruning."""
    model = _model(1, seed=9)
    images, K, cfw = _observation(seed=9)
    one = dataclasses.replace(get_preset("tiny").policy, candidates=48, batch=24, steps=1)
    with torch.no_grad():
        fast = observation_value_fn(model, images, K, cfw)
        slow = observation_value_fn(model, images, K, cfw, by_hand=False)
    assert isinstance(fast, PoseValue) and not isinstance(slow, PoseValue)
    a = optimise(fast, Workspace(), one, generator=torch.Generator().manual_seed(10))
    b = optimise(slow, Workspace(), one, generator=torch.Generator().manual_seed(10))
    torch.testing.assert_close(a.values, b.values, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a.positions, b.positions, rtol=1e-4, atol=1e-5)
    six = dataclasses.replace(one, steps=6)
    for cfg in (six, dataclasses.replace(six, prune_every=2, prune_keep=0.5, prune_min=4)):
        a = optimise(fast, Workspace(), cfg, generator=torch.Generator().manual_seed(11))
        b = optimise(slow, Workspace(), cfg, generator=torch.Generator().manual_seed(11))
        assert len(a) == len(b)
        assert abs(float(a.values[0] - b.values[0])) <= 0.01 * abs(float(b.values[0]))


def test_what_it_does_not_cover_stays_on_autograd():
    model = _model(1)
    assert supports(model)
    model.readout.train()
    assert not supports(model)  # a readout in training
    model.readout.eval()
    next(model.backbone.parameters()).requires_grad_(True)
    assert not supports(model)  # a backbone in training (the base variant's training)
    clip = GraspValueModel.create(MVNeRF(get_preset("tiny").nerf), 1, "clip", clip_dim=16)
    clip.freeze_backbone()
    clip.readout.eval()
    assert isinstance(clip.readout, ClipGraspValueReadout) and not supports(clip)
    with pytest.raises(ValueError, match="frozen backbone"):
        PoseValue(clip, _sources(clip, *_observation()))


def test_policy_config_batches_meet_chunks():
    """Batches smaller than a chunk and larger than one, as the pruned policy makes them."""
    model = _model(1, seed=12)
    sources = _sources(model, *_observation(seed=12))
    fn = PoseValue(model, sources, rows_per_chunk=126 * 5)
    for n in (1, 5, 16, 33):
        pos, quat = uniform_poses(n, Workspace(), torch.Generator().manual_seed(n))
        g_pos, g_quat, values = fn.value_and_grad(pos, quat)
        v64, gp64, gq64 = _autograd(model, sources, pos, quat, torch.float64)
        assert values.shape == (n,) and g_pos.shape == (n, 3) and g_quat.shape == (n, 4)
        assert _rel(g_pos, gp64) < 1e-4 and _rel(g_quat, gq64) < 1e-4
    assert PolicyConfig().batch > 0
