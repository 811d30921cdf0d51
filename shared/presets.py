"""The three scales fedgrasp runs at: `tiny` (CI, demo), `small` (CPU hours), `paper` (thesis, GPU).

A preset only changes numbers; every code path is the same. Later parts of the pipeline add
their own sections here (NeRF, grasp, policy) next to the rendering one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.config.compare import CompareConfig
from shared.config.grasp import GraspTrainConfig
from shared.config.nerf import (
    EncoderConfig,
    FieldConfig,
    NerfConfig,
    SamplingConfig,
    TrainConfig,
    ViTConfig,
)
from shared.config.policy import PolicyConfig
from shared.config.render import RenderPreset
from shared.errors import UserError


@dataclass(frozen=True)
class Preset:
    name: str
    render: RenderPreset
    nerf: NerfConfig = field(default_factory=NerfConfig)
    nerf_train: TrainConfig = field(default_factory=TrainConfig)
    grasp: GraspTrainConfig = field(default_factory=GraspTrainConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    compare: CompareConfig = field(default_factory=CompareConfig)


TINY_NERF = NerfConfig(
    EncoderConfig(
        cnn_channels=16,
        vit=ViTConfig(image_size=32, patch_size=8, dim=48, depth=4, heads=3),
        vit_channels=(8, 8, 16, 16),
        feature_channels=32,
    ),
    FieldConfig(width=32, position_frequencies=6, direction_frequencies=2),
    SamplingConfig(coarse=16, fine=16),
)
SMALL_NERF = NerfConfig(
    EncoderConfig(
        cnn_channels=32,
        vit=ViTConfig(image_size=64, patch_size=8, dim=96, depth=4, heads=3),
        vit_channels=(16, 32, 32, 64),
        feature_channels=64,
    ),
    FieldConfig(width=64, position_frequencies=8, direction_frequencies=4),
    SamplingConfig(coarse=32, fine=32),
)

PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        "tiny",
        RenderPreset(width=80, height=60, views_per_scene=6, train_scenes=4, test_scenes=1),
        TINY_NERF,
        TrainConfig(
            batch_size=2,
            rays_per_sample=128,
            steps=200,
            lr_field=1e-3,
            lr_encoder=1e-4,
            log_every=10,
            checkpoint_every=100,
            workers=0,
        ),
        GraspTrainConfig(
            batch_size=2,
            steps=40,
            lr_readout=1e-3,
            lr_field=1e-3,
            lr_encoder=1e-4,
            negatives=63,
            near_negatives=8,
            perturbations=8,
            log_every=5,
            checkpoint_every=20,
        ),
        PolicyConfig(candidates=64, steps=8, batch=64),
        CompareConfig(
            rounds=2,
            grasp_scenes=1,
            grasp_repeats=1,
            default_policy_repeats=1,
            round_timeout=900.0,
            diagnosis_data_scenes=2,
            diagnosis_episodes=1,
        ),
    ),
    "small": Preset(
        "small",
        RenderPreset(width=160, height=120, views_per_scene=20, train_scenes=64, test_scenes=8),
        SMALL_NERF,
        TrainConfig(
            batch_size=4,
            rays_per_sample=128,
            steps=8_000,
            lr_field=5e-4,
            lr_encoder=5e-5,
            log_every=50,
            checkpoint_every=500,
            workers=1,
        ),
        GraspTrainConfig(batch_size=8, steps=1500, log_every=25, checkpoint_every=250, workers=1),
        PolicyConfig(candidates=2000, steps=32, batch=1000),
        CompareConfig(rounds=20, grasp_scenes=5, grasp_repeats=2, default_policy_repeats=2, round_timeout=3600.0),
    ),
    "paper": Preset(
        "paper",
        RenderPreset(width=640, height=480, views_per_scene=50, train_scenes=626, test_scenes=80),
        NerfConfig(),
        TrainConfig(),
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None
