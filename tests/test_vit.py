"""The ViT branch: timm-named checkpoints load exactly, taps have the right shapes, block 0 matches by hand."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from timm_checkpoint import save, timm_state

from shared.config.nerf import ViTConfig
from shared.nerf.vit import VisionTransformer, ViTWeightsError, load_timm_weights

TINY = ViTConfig(image_size=32, patch_size=8, dim=48, depth=4, heads=3)


@pytest.fixture()
def loaded(tmp_path) -> tuple[VisionTransformer, dict[str, torch.Tensor], dict]:
    state = timm_state(TINY)
    model = VisionTransformer(TINY).eval()
    report = load_timm_weights(model, save(state, tmp_path / "model.safetensors"))
    return model, state, report


def test_load_is_exact_and_ignores_head(loaded, tmp_path):
    model, state, report = loaded
    params = dict(model.named_parameters())
    assert set(params) == set(state) - {"head.weight", "head.bias"}
    for name, param in params.items():
        assert torch.equal(param.detach(), state[name]), name
    assert report == {
        "path": str(tmp_path / "model.safetensors"),
        "sha256": hashlib.sha256((tmp_path / "model.safetensors").read_bytes()).hexdigest(),
        "resampled_pos_embed": False,
        "ignored_keys": ["head.bias", "head.weight"],
    }


def test_taps_shapes_determinism_and_batch_independence(loaded):
    model, _, _ = loaded
    gen = torch.Generator().manual_seed(1)
    images = torch.randn(2, 3, 32, 32, generator=gen)
    with torch.no_grad():
        taps = model(images)
        again = model(images)
        changed = images.clone()
        changed[1] = torch.randn(3, 32, 32, generator=gen)
        other = model(changed)
    assert len(taps) == 4
    assert all(t.shape == (2, TINY.dim, TINY.grid, TINY.grid) for t in taps)
    assert all(torch.equal(a, b) for a, b in zip(taps, again))
    for a, b in zip(taps, other):
        assert torch.allclose(a[0], b[0], atol=1e-6)
        assert not torch.allclose(a[1], b[1], atol=1e-3)
    # the taps differ from one another (they are taken at different depths)
    assert not torch.allclose(taps[0], taps[1], atol=1e-3)


def test_first_block_matches_manual_computation(loaded):
    model, w, _ = loaded
    images = torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    d, heads = TINY.dim, TINY.heads
    hd = d // heads

    def ln(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        mu = x.mean(-1, keepdim=True)
        var = ((x - mu) ** 2).mean(-1, keepdim=True)
        return (x - mu) / torch.sqrt(var + 1e-6) * weight + bias

    # patch embedding by hand: cut the image into patches and apply the projection as a matrix
    p, g = TINY.patch_size, TINY.grid
    patches = images.reshape(2, 3, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(2, g * g, 3 * p * p)
    tokens = patches @ w["patch_embed.proj.weight"].reshape(d, -1).T + w["patch_embed.proj.bias"]
    x = torch.cat([w["cls_token"].expand(2, 1, d), tokens], dim=1) + w["pos_embed"]

    b = "blocks.0."
    y = ln(x, w[b + "norm1.weight"], w[b + "norm1.bias"])
    qkv = y @ w[b + "attn.qkv.weight"].T + w[b + "attn.qkv.bias"]
    q, k, v = qkv.split(d, dim=-1)
    split = lambda t: t.reshape(2, -1, heads, hd).transpose(1, 2)  # noqa: E731
    q, k, v = split(q), split(k), split(v)
    att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1) @ v
    att = att.transpose(1, 2).reshape(2, -1, d) @ w[b + "attn.proj.weight"].T + w[b + "attn.proj.bias"]
    x1 = x + att
    z = ln(x1, w[b + "norm2.weight"], w[b + "norm2.bias"])
    hidden = z @ w[b + "mlp.fc1.weight"].T + w[b + "mlp.fc1.bias"]
    hidden = 0.5 * hidden * (1 + torch.erf(hidden / math.sqrt(2)))  # exact GELU
    expected = x1 + hidden @ w[b + "mlp.fc2.weight"].T + w[b + "mlp.fc2.bias"]

    with torch.no_grad():
        embedded = model.embed(images)
        out = model.blocks[0](embedded)
    assert torch.allclose(embedded, x, atol=1e-5)
    assert torch.allclose(out, expected, atol=1e-5)


def test_pos_embed_resampled_when_grid_differs(tmp_path):
    big = ViTConfig(image_size=64, patch_size=8, dim=48, depth=4, heads=3)  # grid 8
    state = timm_state(big, grid=4)
    state["pos_embed"][:, 1:] = 0.25  # a constant grid must stay constant under bicubic resampling
    model = VisionTransformer(big)
    report = load_timm_weights(model, save(state, tmp_path / "small-grid.safetensors"))
    assert report["resampled_pos_embed"] is True
    pos = model.pos_embed.detach()
    assert pos.shape == (1, 1 + 64, 48)
    assert torch.equal(pos[:, :1], state["pos_embed"][:, :1])
    assert torch.allclose(pos[:, 1:], torch.full_like(pos[:, 1:], 0.25), atol=1e-6)

    # a non-constant grid: matches an independent bicubic resize of the 4x4 grid
    state = timm_state(big, seed=3, grid=4)
    load_timm_weights(model, save(state, tmp_path / "varied.safetensors"))
    grid4 = state["pos_embed"][:, 1:].reshape(1, 4, 4, 48).permute(0, 3, 1, 2)
    ref = F.interpolate(grid4, size=(8, 8), mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, 64, 48)
    assert torch.allclose(model.pos_embed.detach()[:, 1:], ref, atol=1e-6)

    same = VisionTransformer(TINY)
    assert (
        load_timm_weights(same, save(timm_state(TINY), tmp_path / "same.safetensors"))["resampled_pos_embed"] is False
    )


def _assert_one_line_error(model: VisionTransformer, path: Path, needle: str) -> None:
    with pytest.raises(ViTWeightsError) as info:
        load_timm_weights(model, path)
    message = str(info.value)
    assert "\n" not in message and needle in message, message


def test_errors(tmp_path):
    model = VisionTransformer(TINY)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = timm_state(TINY)
    del state["blocks.2.mlp.fc1.bias"]
    _assert_one_line_error(model, save(state, tmp_path / "missing.safetensors"), "blocks.2.mlp.fc1.bias")

    state = timm_state(TINY)
    state["blocks.1.attn.qkv.weight"] = torch.zeros(3 * TINY.dim, TINY.dim + 1)
    _assert_one_line_error(model, save(state, tmp_path / "shape.safetensors"), "blocks.1.attn.qkv.weight")

    state = timm_state(TINY)
    state["blocks.4.norm1.weight"] = torch.ones(TINY.dim)  # a deeper checkpoint must not load silently
    _assert_one_line_error(model, save(state, tmp_path / "deeper.safetensors"), "blocks.4.norm1.weight")

    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json\n at all}" + bytes(range(256)))
    _assert_one_line_error(model, corrupt, "corrupt.safetensors")
    _assert_one_line_error(model, tmp_path / "absent.safetensors", "absent.safetensors")

    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # failed loads left it alone

    with pytest.raises(ValueError, match="multiple of 4"):
        VisionTransformer(ViTConfig(image_size=32, patch_size=8, dim=48, depth=6, heads=3))
