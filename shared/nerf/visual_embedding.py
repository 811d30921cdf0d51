"""Visual embedding G (thesis 3.2.1, appendix B): a CNN branch for local features and a ViT
branch tapped after every quarter of its blocks, fused into one pixel-aligned feature grid at
half the image resolution."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from shared.config.nerf import EncoderConfig
from shared.nerf.vit import VisionTransformer

VIT_SCALES = (4, 8, 16, 32)  # the taps become maps at 1/4, 1/8, 1/16, 1/32 of the ViT input


class ConvResBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn0 = nn.BatchNorm2d(channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.bn1(self.conv1(F.relu(self.bn0(self.conv0(x))))))


def _resampler(channels_in: int, channels_out: int, factor: float) -> nn.Module:
    """1x1 projection, then a deconvolution (factor > 1) or strided convolution (factor < 1)."""
    layers: list[nn.Module] = [nn.Conv2d(channels_in, channels_out, 1)]
    if factor > 1:
        k = int(round(factor))
        layers.append(nn.ConvTranspose2d(channels_out, channels_out, k, stride=k))
    elif factor < 1:
        k = int(round(1 / factor))
        layers.append(nn.Conv2d(channels_out, channels_out, k, stride=k))
    return nn.Sequential(*layers)


class VisualEmbedding(nn.Module):
    mean: torch.Tensor  # buffers (register_buffer below)
    std: torch.Tensor

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.cnn_channels
        self.stem = nn.Sequential(nn.Conv2d(3, c, 7, stride=2, padding=3, bias=False), nn.BatchNorm2d(c), nn.ReLU())
        self.cnn = nn.Sequential(*(ConvResBlock(c) for _ in range(3)))
        self.vit = VisionTransformer(cfg.vit)
        size, grid = cfg.vit.image_size, cfg.vit.grid
        for s in VIT_SCALES:
            if size % s or not math.log2(size / s / grid).is_integer():
                raise ValueError(
                    f"ViT input {size} with grid {grid} cannot make a 1/{s} map by a power-of-two resampling"
                )
        self.reassemble = nn.ModuleList(
            _resampler(cfg.vit.dim, ch, (size // s) / grid) for s, ch in zip(VIT_SCALES, cfg.vit_channels)
        )
        self.fuse = nn.Conv2d(c + sum(cfg.vit_channels), cfg.feature_channels, 1)
        self.register_buffer("mean", torch.tensor(cfg.vit_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.vit_std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (N, 3, H, W) in [0, 1] -> features (N, feature_channels, ceil(H/2), ceil(W/2))."""
        local = self.cnn(self.stem(images * 2 - 1))
        size = self.cfg.vit.image_size
        vit_in = F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False)
        taps = self.vit((vit_in - self.mean) / self.std)
        maps = [
            F.interpolate(r(t), size=local.shape[-2:], mode="bilinear", align_corners=False)
            for r, t in zip(self.reassemble, taps)
        ]
        return self.fuse(torch.cat([local, *maps], 1))
