"""mVNeRF invariances: any number of source views, their order, duplicated views; activations."""

import pytest
import torch

from shared.config.presets import get_preset
from shared.nerf.model import MVNeRF


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = MVNeRF(get_preset("tiny").nerf).eval()
    return m


def views(n, seed=0, H=60, W=80):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(1, n, 3, H, W, generator=g)
    K = torch.tensor([[76.9, 0, 39.5], [0, 76.9, 29.5], [0, 0, 1.0]]).expand(1, n, 3, 3)
    cfw = torch.eye(4).repeat(1, n, 1, 1)
    for i in range(n):  # cameras 0.8 m from the origin, looking at it from different sides
        a = torch.tensor(0.7 * i)
        R = torch.tensor([[torch.cos(a), 0, -torch.sin(a)], [0, 1, 0], [torch.sin(a), 0, torch.cos(a)]])
        cfw[0, i, :3, :3] = R
        cfw[0, i, :3, 3] = torch.tensor([0, 0, 0.8])
    return images, K, cfw


def queries(n=64):
    g = torch.Generator().manual_seed(5)
    return (torch.rand(1, n, 3, generator=g) - 0.5) * 0.3, torch.nn.functional.normalize(
        torch.randn(1, n, 3, generator=g), dim=-1
    )


@torch.no_grad()
def test_source_view_order_does_not_matter(model):
    images, K, cfw = views(3)
    x, d = queries()
    a = model.query(model.encode(images, K, cfw), x, d)
    perm = torch.tensor([2, 0, 1])
    b = model.query(model.encode(images[:, perm], K[:, perm], cfw[:, perm]), x, d)
    assert torch.allclose(a.density, b.density, atol=1e-6) and torch.allclose(a.rgb, b.rgb, atol=1e-6)
    for u, v in zip(a.activations.f2, b.activations.f2):
        assert torch.allclose(u, v, atol=1e-6)


@torch.no_grad()
def test_three_copies_of_one_view_equal_that_view(model):
    images, K, cfw = views(1)
    x, d = queries()
    one = model.query(model.encode(images, K, cfw), x, d)
    three = model.query(model.encode(images.repeat(1, 3, 1, 1, 1), K.repeat(1, 3, 1, 1), cfw.repeat(1, 3, 1, 1)), x, d)
    assert torch.allclose(one.density, three.density, atol=1e-6) and torch.allclose(one.rgb, three.rgb, atol=1e-6)
    assert torch.allclose(one.activations.f1_mean, three.activations.f1_mean, atol=1e-6)


@torch.no_grad()
def test_any_number_of_views_and_the_activations(model):
    x, d = queries(10)
    width = model.cfg.field.width
    for n in (1, 2, 5):
        out = model.query(model.encode(*views(n)), x, d)
        assert out.density.shape == (1, 10) and out.rgb.shape == (1, 10, 3)
        assert torch.all(out.density >= 0) and torch.all((out.rgb >= 0) & (out.rgb <= 1))
        acts = out.activations
        assert acts.f1_mean.shape == (1, 10, width) and len(acts.f2) == 3
        assert all(a.shape == (1, 10, width) for a in acts.f2)


@torch.no_grad()
def test_features_are_pixel_aligned_and_views_matter(model):
    images, K, cfw = views(3)
    sources = model.encode(images, K, cfw)
    assert sources.features.shape[-2:] == (30, 40)  # half the image resolution
    x, d = queries()
    other = model.query(model.encode(torch.rand_like(images), K, cfw), x, d)
    assert not torch.allclose(model.query(sources, x, d).rgb, other.rgb)


def test_rendering_is_differentiable_and_batched(model):
    images, K, cfw = views(3)
    sources = model.encode(images, K, cfw)
    o = torch.zeros(1, 8, 3)
    dirs = torch.nn.functional.normalize(torch.randn(1, 8, 3), dim=-1)
    out = model.render_rays(sources, o, dirs, perturb=False)
    out.fine.rgb.sum().backward()
    assert model.encoder.stem[0].weight.grad is not None
    assert out.fine.t.shape[-1] == model.cfg.sampling.coarse + model.cfg.sampling.fine
