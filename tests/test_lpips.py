"""LPIPS (AlexNet v0.1): checkpoint loading, metric properties, the formula, and failure reasons.

The real torchvision AlexNet weights are not needed: the tests write a torchvision-format
checkpoint with the exact key names and shapes, filled from a seeded generator.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from shared.metrics.lpips import (
    LPIPS,
    LpipsUnavailable,
    default_alexnet_path,
    linear_weights_path,
    load_lpips,
)

# torchvision alexnet().features: (key index, weight shape, stride, padding)
CONVS = [
    (0, (64, 3, 11, 11), 4, 2),
    (3, (192, 64, 5, 5), 1, 2),
    (6, (384, 192, 3, 3), 1, 1),
    (8, (256, 384, 3, 3), 1, 1),
    (10, (256, 256, 3, 3), 1, 1),
]


def fake_alexnet_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}
    for idx, shape, _, _ in CONVS:
        fan_in = shape[1] * shape[2] * shape[3]
        state[f"features.{idx}.weight"] = torch.randn(shape, generator=g) * (2.0 / fan_in) ** 0.5
        state[f"features.{idx}.bias"] = torch.randn(shape[0], generator=g) * 0.01
    state["classifier.1.weight"] = torch.randn(8, 4, generator=g)  # ignored (real: 4096x9216)
    state["classifier.6.bias"] = torch.randn(10, generator=g)
    return state


@pytest.fixture(scope="module")
def lin_path() -> Path:
    try:
        path = linear_weights_path()
    except LpipsUnavailable as e:
        pytest.skip(str(e))
    if not path.is_file():
        pytest.skip(f"torchmetrics LPIPS weights missing: {path}")
    return path


@pytest.fixture(scope="module")
def alex_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("lpips") / "alexnet-owt-7be5be79.pth"
    torch.save(fake_alexnet_state(), path)
    return path


@pytest.fixture(scope="module")
def model(alex_file, lin_path) -> LPIPS:
    return load_lpips(alex_file, lin_path)


def image(seed: int, n: int = 1, h: int = 64, w: int = 64) -> torch.Tensor:
    return torch.rand(n, 3, h, w, generator=torch.Generator().manual_seed(seed))


def test_loads_checkpoints_exactly(model, alex_file, lin_path):
    ckpt = torch.load(alex_file, weights_only=True)
    params = model.features.state_dict()
    assert len(params) == 10
    for idx, _, _, _ in CONVS:
        for kind in ("weight", "bias"):
            assert torch.equal(params[f"{idx}.{kind}"], ckpt[f"features.{idx}.{kind}"])
    lin = torch.load(lin_path, map_location="cpu", weights_only=True)
    assert len(model.lins) == 5
    for i, w in enumerate(model.lins):
        assert torch.equal(w, lin[f"lin{i}.model.1.weight"])
        assert (w >= 0).all()
    assert not model.training
    assert not any(p.requires_grad for p in model.parameters())


def test_metric_properties(model):
    x, y = image(1), image(2)
    with torch.no_grad():
        assert model(x, x).item() == 0.0
        dxy, dyx = model(x, y), model(y, x)
        assert dxy.shape == (1,) and dxy.item() > 0
        torch.testing.assert_close(dxy, dyx)
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(3))
        levels = [model(x, (x + s * noise).clamp(0, 1)).item() for s in (0.02, 0.1, 0.3)]
        assert 0 < levels[0] < levels[1] < levels[2]
        both = model(torch.cat([x, y]), torch.cat([y, x]))
        torch.testing.assert_close(both, torch.cat([dxy, dyx]), rtol=1e-5, atol=1e-7)


def test_formula_recomputed_from_plain_ops(model, alex_file):
    ckpt = torch.load(alex_file, weights_only=True)
    a, b = image(4, n=2), image(5, n=2)
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = torch.zeros(2)
        feats = []
        for x in (a, b):  # AlexNet written out with functional ops from the checkpoint tensors
            h, taps = ((2 * x - 1) - shift) / scale, []
            for i, (idx, _, stride, pad) in enumerate(CONVS):
                if i in (1, 2):
                    h = F.max_pool2d(h, 3, 2)
                h = F.relu(F.conv2d(h, ckpt[f"features.{idx}.weight"], ckpt[f"features.{idx}.bias"], stride, pad))
                taps.append(h)
            feats.append(taps)
        for i, (fa, fb) in enumerate(zip(*feats)):
            torch.testing.assert_close(fa, model.taps(a)[i])
            na = fa / (torch.linalg.vector_norm(fa, dim=1, keepdim=True) + 1e-10)
            nb = fb / (torch.linalg.vector_norm(fb, dim=1, keepdim=True) + 1e-10)
            w = model.lins[i].view(1, -1, 1, 1)
            expected += ((na - nb) ** 2 * w).sum(dim=1).mean(dim=(1, 2))
        torch.testing.assert_close(model(a, b), expected, rtol=1e-5, atol=1e-7)


def test_missing_file_names_path(tmp_path, alex_file, lin_path):
    missing = tmp_path / "nope" / "alexnet.pth"
    with pytest.raises(LpipsUnavailable, match="nope"):
        load_lpips(missing, lin_path)
    with pytest.raises(LpipsUnavailable, match="lin-missing"):
        load_lpips(alex_file, tmp_path / "lin-missing.pth")


def test_bad_checkpoints_rejected(tmp_path, lin_path):
    bad_shape = fake_alexnet_state()
    bad_shape["features.3.weight"] = torch.zeros(192, 64, 3, 3)
    bad_key = fake_alexnet_state()
    bad_key["features.7.weight"] = bad_key.pop("features.8.weight")
    for name, state, reason in (("shape", bad_shape, "features.3.weight"), ("key", bad_key, "features.8.weight")):
        path = tmp_path / f"{name}.pth"
        torch.save(state, path)
        with pytest.raises(LpipsUnavailable, match=reason) as err:
            load_lpips(path, lin_path)
        assert "\n" not in str(err.value)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(LpipsUnavailable, match="garbage.pth"):
        load_lpips(garbage, lin_path)
    with pytest.raises(LpipsUnavailable, match="linear"):
        LPIPS(fake_alexnet_state(), {"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)})


def test_default_path_honours_torch_home(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    assert default_alexnet_path() == tmp_path / "th" / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    monkeypatch.delenv("TORCH_HOME")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_alexnet_path() == tmp_path / "xdg" / "torch" / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert (
        default_alexnet_path() == Path.home() / ".cache" / "torch" / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    )


@pytest.mark.parametrize("h,w", [(60, 80), (20, 24)])
def test_small_images(model, h, w):
    x, y = image(6, n=2, h=h, w=w), image(7, n=2, h=h, w=w)
    with torch.no_grad():
        d = model(x, y)
        assert d.shape == (2,) and torch.isfinite(d).all() and (d > 0).all()
        assert (model(x, x) == 0).all()
