"""The three scales fedgrasp runs at: `tiny` (CI, demo), `small` (CPU hours), `paper` (thesis, GPU).

A preset only changes numbers; every code path is the same. Later parts of the pipeline add
their own sections here (NeRF, grasp, policy) next to the rendering one.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.errors import UserError


@dataclass(frozen=True)
class RenderPreset:
    """Dataset rendering: image size, views per scene and scene counts per scenario."""

    width: int
    height: int
    views_per_scene: int
    train_scenes: int  # per scenario
    test_scenes: int  # per scenario (NVS evaluation)
    near: float = 0.3  # NeRF sampling bounds (thesis: 0.3 / 1.3 m)
    far: float = 1.3


@dataclass(frozen=True)
class Preset:
    name: str
    render: RenderPreset


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", RenderPreset(width=80, height=60, views_per_scene=6, train_scenes=4, test_scenes=2)),
    "small": Preset("small", RenderPreset(width=160, height=120, views_per_scene=20, train_scenes=64, test_scenes=8)),
    "paper": Preset("paper", RenderPreset(width=640, height=480, views_per_scene=50, train_scenes=626, test_scenes=80)),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None
