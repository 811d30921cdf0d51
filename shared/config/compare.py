"""How big a study is at each preset (the backbones' own sizes live in the preset)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CompareConfig:
    rounds: int = 1600  # backbone epochs: federated rounds = local epochs of pool and of chapter 3's backbones
    grasp_scenes: int = 20  # simulated test scenes per scenario (prism-simple's, when the next is set)
    other_grasp_scenes: int | None = None  # the other three scenarios' (None: as grasp_scenes)
    grasp_repeats: int = 6  # policy runs with the tuned policies (thesis 4.2.3 and 5.1.3: six)
    default_policy_repeats: int = 4  # policy runs with the default policy (thesis 3.3.3: four)
    round_timeout: float = 7200.0  # seconds a round may take before its late sites are dropped
    baselines: tuple[str, ...] = ("random", "scripted", "base")  # rows beside the backbones' (see study federated)
    diagnosis_data_scenes: int = 20  # held-out prism-simple scenes with demonstrations (`fedgrasp diagnose`)
    diagnosis_episodes: int = 10  # prism-simple episodes per diagnostic planner (0: value diagnosis only)
    readout_curve: tuple[float, ...] = (0.25, 0.5)  # pool readout checkpoints diagnosed (fractions of its steps)
    backbone_curve: tuple[float, ...] = (0.5,)  # pool backbone checkpoints a readout is trained on and diagnosed
    # `study convergence`: the budgets (rounds = pool epochs) a user might train for, each a real run
    # branched from a trunk (beyond the thesis, which reports only the end point); federation seeds
    # (fed at every budget, pool and pool-fed at the first and last); held-out probe scenes
    convergence_rounds: tuple[int, ...] = (400, 800, 1600)
    convergence_seeds: int = 2
    convergence_extension: int | None = None  # a longer budget, run where fed is not equivalent at the last
    probe_scenes: int = 20  # per scenario, of the evaluation stream at the probe's own seed
    # `study privacy`: central DP's noise multipliers (0: without DP), and the scenes per scenario of the
    # membership-inference attack (as many unseen scenes are rendered as the members it tests)
    privacy_noise: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    attack_scenes: int = 20
    # `study bandwidth`: fed's update codecs (shared/federation/codec.py), "none" first (the reference)
    bandwidth_codecs: tuple[str, ...] = ("none", "dense+fp16", "lowrank:8+fp16", "lowrank:2+fp16", "topk:0.05+fp16")

    def scenes(self, scenario: str) -> int:
        """Test scenes of `scenario` in a grasping table."""
        if scenario == "prism-simple" or self.other_grasp_scenes is None:
            return self.grasp_scenes
        return self.other_grasp_scenes
