"""Plain Vision Transformer (Dosovitskiy et al. 2020, ViT-B/16 family) for the VisionNeRF-style ViT branch.

Parameter names follow timm's ``vit_base_patch16_224`` exactly (pre-norm blocks, LayerNorm eps 1e-6,
exact GELU, qkv with bias), so a timm ``model.safetensors`` loads with :func:`load_timm_weights`.
The forward pass returns four "taps": the patch tokens (cls dropped) after each quarter of the
blocks, the last one after the final ``norm``, each reshaped to a ``(B, D, grid, grid)`` feature map.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.base.errors import UserError
from shared.config.nerf import ViTConfig

IGNORED_PREFIXES = ("head.", "fc_norm.")  # classifier parts of a timm checkpoint the taps never use


class ViTWeightsError(UserError):
    """A ViT checkpoint that cannot be read or does not fit the model; the message is one line."""


class PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, grid², D)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, N, head_dim), scale 1/sqrt(head_dim)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.attn = Attention(cfg.dim, cfg.heads)
        self.norm2 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.mlp = Mlp(cfg.dim, int(cfg.dim * cfg.mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class VisionTransformer(nn.Module):
    """ViT whose ``forward`` returns the four quarter-depth patch-token grids."""

    def __init__(self, cfg: ViTConfig = ViTConfig()) -> None:
        super().__init__()
        if cfg.depth <= 0 or cfg.depth % 4:
            raise ValueError(f"ViT depth must be a positive multiple of 4 (got {cfg.depth})")
        if cfg.dim % cfg.heads:
            raise ValueError(f"ViT dim {cfg.dim} is not divisible by heads {cfg.heads}")
        if cfg.image_size % cfg.patch_size:
            raise ValueError(f"ViT image_size {cfg.image_size} is not a multiple of patch_size {cfg.patch_size}")
        self.cfg = cfg
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.grid**2, cfg.dim))
        self.patch_embed = PatchEmbed(cfg)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.tap_after = tuple(cfg.depth * q // 4 for q in (1, 2, 3, 4))
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def embed(self, images: Tensor) -> Tensor:
        """Patch tokens with the cls token prepended and position embeddings added: (B, 1+grid², D)."""
        s = self.cfg.image_size
        if images.ndim != 4 or images.shape[1:] != (3, s, s):
            raise ValueError(f"ViT expects images of shape (B, 3, {s}, {s}), got {tuple(images.shape)}")
        x = self.patch_embed(images)
        return torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed

    def forward(self, images: Tensor) -> list[Tensor]:
        x, taps, g = self.embed(images), [], self.cfg.grid
        for i, block in enumerate(self.blocks, start=1):
            x = block(x)
            if i in self.tap_after:
                tokens = self.norm(x) if i == self.cfg.depth else x
                taps.append(tokens[:, 1:].transpose(1, 2).reshape(x.shape[0], self.cfg.dim, g, g))
        return taps


def resample_pos_embed(pos_embed: Tensor, grid: int) -> Tensor:
    """Bicubically resize the grid part of a (1, 1+g², D) position embedding to (1, 1+grid², D)."""
    cls, rest = pos_embed[:, :1], pos_embed[:, 1:]
    old, dim = math.isqrt(rest.shape[1]), rest.shape[2]
    img = rest.float().reshape(1, old, old, dim).permute(0, 3, 1, 2)
    img = F.interpolate(img, size=(grid, grid), mode="bicubic", align_corners=False, antialias=False)
    return torch.cat([cls, img.permute(0, 2, 3, 1).reshape(1, grid * grid, dim).to(pos_embed.dtype)], dim=1)


def load_timm_weights(model: VisionTransformer, path: Path) -> dict:
    """Copy a timm ViT safetensors checkpoint into ``model`` (strict); return a small load report."""
    from safetensors.torch import load_file

    path = Path(path)
    try:
        state = load_file(str(path))
    except Exception as exc:  # missing file, truncated header, not safetensors at all ...
        msg = " ".join(f"cannot read ViT weights {path}: {type(exc).__name__}: {exc}".split())
        raise ViTWeightsError(msg) from None
    expected = model.state_dict()
    ignored = sorted(k for k in state if k.startswith(IGNORED_PREFIXES))
    unexpected = sorted(k for k in state if k not in expected and k not in ignored)
    if unexpected:
        raise ViTWeightsError(f"ViT weights {path}: unexpected key {unexpected[0]!r} (different architecture?)")
    pos, want, resampled = state.get("pos_embed"), expected["pos_embed"].shape, False
    if (
        pos is not None
        and pos.shape != want
        and pos.ndim == 3
        and pos.shape[::2] == want[::2]
        and pos.shape[1] > 1
        and math.isqrt(pos.shape[1] - 1) ** 2 == pos.shape[1] - 1
    ):  # a square grid of another size
        state["pos_embed"], resampled = resample_pos_embed(pos, model.cfg.grid), True
    for key, target in expected.items():
        if key not in state:
            raise ViTWeightsError(f"ViT weights {path}: missing key {key!r}")
        if state[key].shape != target.shape:
            raise ViTWeightsError(
                f"ViT weights {path}: key {key!r} has shape {tuple(state[key].shape)}, "
                f"model expects {tuple(target.shape)}"
            )
    with torch.no_grad():
        for key, target in expected.items():
            target.copy_(state[key])
    sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"path": str(path), "sha256": sha256, "resampled_pos_embed": resampled, "ignored_keys": ignored}


PROVENANCE_KEYS = ("vit_pretrained", "vit_weights", "vit_sha256")


def weights_provenance(report: dict | None) -> dict:
    """What a checkpoint's sidecar records of where its ViT's initial weights came from, given
    `load_timm_weights`'s report (None: random initialisation)."""
    if report is None:
        return {"vit_pretrained": False, "vit_weights": None, "vit_sha256": None}
    return {"vit_pretrained": True, "vit_weights": report["path"], "vit_sha256": report["sha256"]}
