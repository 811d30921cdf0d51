"""Dataset rendering settings per preset (image size, views per scene, scene counts)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RenderPreset:
    """Dataset rendering: image size, views per scene and scene counts per scenario."""

    width: int
    height: int
    views_per_scene: int
    train_scenes: int  # per scenario
    test_scenes: int  # per scenario (NVS evaluation)
