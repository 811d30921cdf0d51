"""Volume rendering, sampling and rays against hand-worked cases."""

import math

import numpy as np
import torch

from shared.geometry import CameraIntrinsics, project_points, spherical_camera_pose
from shared.nerf.positional_encoding import encoded_size, positional_encoding
from shared.nerf.rays import pixel_grid, pixel_rays
from shared.nerf.renderer import volume_render
from shared.nerf.sampler import importance_samples, stratified_samples


def render(density, colour, t):
    rgb = torch.as_tensor(colour, dtype=torch.float64).expand(*density.shape, 3)
    return volume_render(density, rgb, t, torch.ones(density.shape[:-1], dtype=torch.float64))


def test_empty_space_renders_nothing():
    t = torch.linspace(0.3, 1.3, 64, dtype=torch.float64)[None]
    out = render(torch.zeros_like(t), [1.0, 0.5, 0.2], t)
    assert torch.allclose(out.rgb, torch.zeros(1, 3, dtype=torch.float64)) and out.opacity.item() == 0.0
    assert out.depth.item() == 0.0 and torch.all(out.weights == 0)


def test_opaque_slab_at_known_depth():
    t = torch.linspace(0.3, 1.3, 201, dtype=torch.float64)[None]
    density = torch.where(t >= 0.8, torch.tensor(1e4, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64))
    out = render(density, [0.2, 0.4, 0.6], t)
    assert torch.allclose(out.rgb, torch.tensor([[0.2, 0.4, 0.6]], dtype=torch.float64), atol=1e-9)
    first = int(torch.nonzero(t[0] >= 0.8)[0])
    assert math.isclose(out.depth.item(), t[0, first].item(), abs_tol=1e-9)  # all weight on the slab's front
    assert math.isclose(out.weights[0, first].item(), 1.0, abs_tol=1e-9)


def test_constant_density_matches_the_exponential_law():
    sigma, near, far, n = 2.0, 0.3, 1.3, 1000
    t = torch.linspace(near, far, n, dtype=torch.float64)[None]
    out = render(torch.full_like(t, sigma), [1.0, 1.0, 1.0], t)
    # the last interval is infinite, so all light is absorbed by the end: opacity 1
    assert math.isclose(out.opacity.item(), 1.0, rel_tol=1e-9)
    # weights follow sigma exp(-sigma (t - near)) dt
    dt = (far - near) / (n - 1)
    expected = (1 - math.exp(-sigma * dt)) * torch.exp(-sigma * (t[0, :-1] - near))
    assert torch.allclose(out.weights[0, :-1], expected, rtol=1e-6)
    # expected depth of the truncated exponential plus the remainder at the last sample
    # E[t] = int_near^far t sigma e^{-sigma (t - near)} dt + far e^{-sigma (far - near)} = near + (1 - e^{-sigma L}) / sigma
    mean = near + (1 - math.exp(-sigma * (far - near))) / sigma
    assert math.isclose(out.depth.item(), mean, rel_tol=2e-3)


def test_ray_scale_enters_the_interval_length():
    t = torch.linspace(0.3, 1.3, 50, dtype=torch.float64)[None]
    d = torch.full_like(t, 0.5)
    a = volume_render(d, torch.ones(1, 50, 3, dtype=torch.float64), t, torch.tensor([2.0], dtype=torch.float64))
    b = volume_render(2 * d, torch.ones(1, 50, 3, dtype=torch.float64), t, torch.tensor([1.0], dtype=torch.float64))
    assert torch.allclose(a.weights, b.weights)


def test_stratified_samples_cover_their_bins():
    g = torch.Generator().manual_seed(0)
    t = stratified_samples(0.3, 1.3, 10, (4, 5), perturb=True, generator=g)
    edges = torch.linspace(0.3, 1.3, 11)
    assert t.shape == (4, 5, 10) and torch.all(t >= edges[:-1]) and torch.all(t <= edges[1:])
    mid = stratified_samples(0.3, 1.3, 10, (1,), perturb=False)
    assert torch.allclose(mid[0], 0.5 * (edges[:-1] + edges[1:]))


def test_importance_samples_follow_the_weights():
    t = torch.linspace(0.3, 1.3, 65)[None]
    weights = torch.zeros(1, 65)
    weights[0, 40] = 1.0  # all mass around t[40]
    fine = importance_samples(t, weights, 64, perturb=True, generator=torch.Generator().manual_seed(1))
    assert fine.shape == (1, 129) and torch.all(fine[:, 1:] >= fine[:, :-1])
    new = fine[0][~torch.isin(fine[0], t[0])]
    assert ((new > t[0, 39]) & (new < t[0, 41])).float().mean() > 0.95


def test_rays_pass_through_their_pixels():
    intr = CameraIntrinsics.d415(80, 60)
    pose = spherical_camera_pose(0.8, 45.0, 30.0)
    uv = pixel_grid(60, 80)[None].double()
    o, d = pixel_rays(torch.tensor(intr.K)[None], torch.tensor(pose.matrix())[None], uv)
    depth = torch.rand(1, uv.shape[1], 1, dtype=torch.float64) + 0.3
    points = (o + depth * d)[0].numpy()
    uv_back, z = project_points(points, pose, intr)
    assert np.allclose(uv_back, uv[0].numpy(), atol=1e-9) and np.allclose(z, depth[0, :, 0].numpy())


def test_positional_encoding():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    pe = positional_encoding(x, 3)
    assert pe.shape[-1] == encoded_size(3, 3) == 21
    assert torch.allclose(pe[0, :3], x[0])
    assert math.isclose(pe[0, 3].item(), math.sin(math.pi * 0.25), abs_tol=1e-6)
