"""Typed configuration of the mVNeRF backbone (its ViT, encoder, field, sampling) and its training
(values per preset: shared.config.presets)."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ViTConfig:
    image_size: int = 224  # square input side (images are resized to this by the caller)
    patch_size: int = 16
    dim: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    # paper: ViT-B/16 at 224 (the defaults); tiny/small presets use e.g. image_size=64, patch 8/16, dim 96-192, depth 4, heads 3

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size


@dataclass(frozen=True)
class EncoderConfig:
    cnn_channels: int = 64  # 7x7 stride-2 conv, then 3 residual blocks
    vit: ViTConfig = dataclasses.field(default_factory=ViTConfig)
    vit_channels: tuple[int, int, int, int] = (32, 64, 128, 256)  # maps at 1/4, 1/8, 1/16, 1/32 of the ViT input
    feature_channels: int = 256  # the pixel-aligned grid, at half the image resolution
    vit_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)  # input normalisation the ViT weights expect
    vit_std: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class FieldConfig:
    width: int = 128  # VisionNeRF uses 512
    f1_blocks: int = 3  # per source view
    f2_blocks: int = 3  # after the mean over views
    position_frequencies: int = 10
    direction_frequencies: int = 4


@dataclass(frozen=True)
class SamplingConfig:
    near: float = 0.3
    far: float = 1.3
    coarse: int = 64
    fine: int = 64


@dataclass(frozen=True)
class NerfConfig:
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NerfConfig:
        enc = dict(d["encoder"])
        enc["vit"] = ViTConfig(**enc["vit"])
        enc = {k: tuple(v) if isinstance(v, list) else v for k, v in enc.items()}
        return NerfConfig(EncoderConfig(**enc), FieldConfig(**d["field"]), SamplingConfig(**d["sampling"]))


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (thesis table 3.1): warm-up, hold, fine-tune as fractions of the run."""

    batch_size: int = 8
    rays_per_sample: int = 512
    steps: int = 500_000
    lr_field: float = 1e-4
    lr_encoder: float = 1e-5
    warmup_fraction: float = 0.02
    finetune_fraction: float = 0.9  # from here on the rates drop by finetune_factor
    finetune_factor: float = 0.1
    grad_clip: float = 1.0
    log_every: int = 100
    checkpoint_every: int = 5000
    workers: int = 2  # DataLoader processes
