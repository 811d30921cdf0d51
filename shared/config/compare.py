"""How big a study is at each preset (the backbones' own sizes live in the preset)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CompareConfig:
    rounds: int = 1600  # backbone epochs: federated rounds = local epochs of pool and of chapter 3's backbones
    grasp_scenes: int = 20  # simulated test scenes per scenario
    grasp_repeats: int = 6  # policy runs with the tuned policies (thesis 4.2.3 and 5.1.3: six)
    default_policy_repeats: int = 4  # policy runs with the default policy (thesis 3.3.3: four)
    round_timeout: float = 7200.0  # seconds a round may take before its late sites are dropped
