"""How big a comparison is at each preset (the backbones' own sizes live in the preset)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CompareConfig:
    rounds: int = 1600  # federated rounds = local epochs of the pool backbone (the thesis matches global epochs)
    grasp_scenes: int = 20  # simulated test scenes per scenario
    grasp_repeats: int = 3  # policy seeds per scene
    round_timeout: float = 7200.0  # seconds a round may take before its late sites are dropped
