"""The three scales fedgrasp runs at: `tiny` (CI, demo), `small` (CPU hours), `paper` (thesis, GPU).

A preset only changes numbers; every code path is the same. Later parts of the pipeline add
their own sections here (NeRF, grasp, policy) next to the rendering one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from shared.base.errors import UserError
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
TINY_TRAIN = TrainConfig(
    batch_size=2,
    rays_per_sample=128,
    steps=200,
    lr_field=1e-3,
    lr_encoder=1e-4,
    log_every=10,
    checkpoint_every=100,
    workers=0,
)
TINY_GRASP = GraspTrainConfig(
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
)
PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        "tiny",
        RenderPreset(width=80, height=60, views_per_scene=6, train_scenes=4, test_scenes=1),
        TINY_NERF,
        TINY_TRAIN,
        TINY_GRASP,
        # 32 candidates: tiny's models grasp nothing (with 64, the demo's pool diagnosis on held-out
        # episodes: strict success 0.00 from uniform candidates and from verified grasps), so the
        # policy only has to run there; a plan costs about its candidate count
        # (a tiny 1-view plan on 3 views, one thread: 1.88 s with 64, 0.87 s with 32), and tiny's
        # evaluations are most of the demo's and the suite's time
        PolicyConfig(candidates=32, steps=8, batch=32),
        CompareConfig(
            rounds=2,
            grasp_scenes=1,
            grasp_repeats=1,
            default_policy_repeats=1,
            round_timeout=900.0,
            diagnosis_data_scenes=2,
            diagnosis_episodes=1,
            readout_curve=(0.5,),
            # one budget and one seed: the suite's time (its end-to-end test ran 293 s with budgets 1 and 2);
            # the 2-round budget still branches from its trunk, and the other points run the same code at small
            convergence_rounds=(2,),
            convergence_seeds=1,
            probe_scenes=1,
            privacy_noise=(0.0, 1.0),
            attack_scenes=2,
            bandwidth_codecs=("none", "lowrank:2+fp16"),
        ),
    ),
    # small: the largest scale at which the whole comparison runs on 2 CPU cores in about 3 hours and
    # grasping works: tiny's networks, which already grasp (docs/results/small), at 160x120
    # on 160 scenes per scenario, 10 rounds (= pool epochs, ~3,200 steps), tiny's readout settings for
    # 3,000 steps and 512 policy candidates (the evaluations were 55 % of the wall with 1,024). The
    # candidate count was compared on held-out scenes (seeds 1000 and 2000 of the evaluation stream),
    # never the test scenes; that comparison's files were not kept, so this comment states no figure
    # from it, and a choice made again must be made on held-out scenes (`fedgrasp tune`).
    "small": Preset(
        "small",
        RenderPreset(width=160, height=120, views_per_scene=6, train_scenes=160, test_scenes=4),
        TINY_NERF,
        replace(TINY_TRAIN, steps=3_000, log_every=50, checkpoint_every=250),
        replace(TINY_GRASP, steps=3_000, log_every=50, checkpoint_every=250),
        PolicyConfig(candidates=512, steps=32, batch=512),
        CompareConfig(
            rounds=10,
            # sized to decide (shared/evaluation/paired.py) from what the comparison measured
            # (docs/results/small/comparison/report.md, its sizing line): the models disagree on 35 % of
            # prism-simple's objects and objects sharing a scene give a design effect of 1.49, so a
            # paired difference of 0.10 at power 0.8 needs about 431 objects: 180 scenes (452; 2.5 per
            # scene). It was first sized at 120 on assumptions (25 % and 1.5: 311 objects) and grown
            # to 180 with new scenes once the run had measured them (`--grasp-scenes`). 30 scenes in
            # each other scenario; one repeat, since repeats of the same scenes add little (their
            # outcomes agree closely) while new scenes are new evidence
            grasp_scenes=180,
            other_grasp_scenes=30,
            grasp_repeats=1,
            default_policy_repeats=2,
            round_timeout=3600.0,
            diagnosis_data_scenes=20,
            diagnosis_episodes=4,
            convergence_rounds=(10, 20, 40),
            convergence_extension=80,  # where fed's PSNR is not equivalent to pool's at 40: ~4.9 h more (plan.json)
            # 8 probe scenes per scenario (~80 objects per point): the convergence study's plan from the
            # comparison's measured stage costs is then ~10.4 h of 2 cores (20 per scenario: 13.6 h; its
            # plan.json), so its strict-success gaps are coarse and its PSNR gaps the primary curve
            probe_scenes=8,
            attack_scenes=8,  # 8 x 6 images per scenario on each side: ~4 min of rendering per point
        ),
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
