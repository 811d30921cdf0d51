"""`fedgrasp study variants`: the thesis's six grasp models in simulation (tables 3.5/3.6 with the
default policy, 4.3/4.4 with each model's tuned policy of table 4.2).

Models: base grasp (backbone from scratch, trained jointly), mVNeRF grasp (frozen backbone, pose
loss) and mVNeRF dGrasp (frozen, pose + trajectory loss), each with 1 and 3 source views. The
backbones (1-view, 3-view) and all grasp models learn from the same prism-simple scenes.

Run directory:
    data/           train-prism-simple.mcap (scenes with demonstrations), manifest.json
    runs/           1v/ and 3v/ (train-nerf runs);  backbones/  1v.json, 3v.json
    grasp/          KEY/ (train-grasp run; KEY e.g. dgrasp-1v), KEY-default.json, KEY-tuned.json, KEY-landscape/
    timings.json, report.md
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from shared.base.files import atomic_write_json
from shared.studies import paired_report, report
from shared.studies.reference import DEFAULT_POLICY, MODEL_NAMES, TUNED_POLICY
from shared.studies.stages import (
    Setup,
    draw_landscape,
    evaluate_grasping,
    render_demonstrations,
    train_grasp_model,
    train_local_backbone,
)
from shared.studies.study import Study, open_study

TABLES = (
    ("3.5", "strict_success", "default", "strict success rate, default policy"),
    ("3.6", "lifted_with_recovery", "default", "object-lifted rate with recovery, default policy"),
    ("4.3", "strict_success", "tuned", "strict success rate, each model's tuned policy (table 4.2)"),
    ("4.4", "lifted_with_recovery", "tuned", "object-lifted rate with recovery, tuned policies"),
)


class VariantsStudy(Study):
    label: ClassVar[str] = "study variants"


def key(variant: str, views: int) -> str:
    return f"{variant}-{views}v"


def run_variants_study(run_dir: Path, setup: Setup, resume: bool) -> Path:
    """Data, two backbones, six grasp models and their evaluations, each a resumable stage; returns report.md."""
    from shared.config.policy import tuned_policy_name

    open_study(run_dir, "study.json", {"study": "variants", **setup.settings()}, resume)
    s = VariantsStudy(run_dir)
    demos = Path(s.stage("data", s.path("data", "manifest.json"), lambda: render_data(s, setup))["train"])
    backbones = {
        v: s.stage(
            f"{v}v: backbone",
            s.path("backbones", f"{v}v.json"),
            lambda: train_local_backbone(
                setup, [demos], v, s.path("runs", f"{v}v"), s.path("backbones", f"{v}v.json"), f"prism-simple {v}v"
            ),
        )
        for v in (1, 3)
    }
    cc = setup.preset.compare
    for (variant, views), name in MODEL_NAMES.items():
        k, backbone = key(variant, views), None if variant == "base" else backbones[views]
        model = s.stage(
            f"{name}: training",
            s.path("grasp", k, "model.safetensors"),
            lambda: train_grasp_model(setup, demos, variant, views, backbone, s.path("grasp", k)),
        )
        if (variant, views) in DEFAULT_POLICY["strict_success"]:
            s.stage(
                f"{name}: default policy",
                s.path("grasp", f"{k}-default.json"),
                lambda: evaluate_grasping(
                    setup, model, "default", cc.default_policy_repeats, s.path("grasp", f"{k}-default.json")
                ),
            )
        tuned = tuned_policy_name(variant, views)
        s.stage(
            f"{name}: tuned policy",
            s.path("grasp", f"{k}-tuned.json"),
            lambda: evaluate_grasping(setup, model, tuned, cc.grasp_repeats, s.path("grasp", f"{k}-tuned.json")),
        )
        s.stage(
            f"{name}: landscape",
            s.path("grasp", f"{k}-landscape", "landscapes.png"),
            lambda: draw_landscape(model, demos, s.path("grasp", f"{k}-landscape"), name),
        )
    return write_report(run_dir, setup)


def render_data(s: Study, setup: Setup) -> dict:
    """prism-simple training scenes with demonstrations (seed 0): the backbones' and the readouts' data."""
    manifest = {"train": render_demonstrations(setup, s.path("data", "train-prism-simple.mcap"), 0)}
    atomic_write_json(s.path("data", "manifest.json"), manifest)
    return manifest


def write_report(run_dir: Path, setup: Setup) -> Path:
    from shared.config.policy import POLICY_DIR

    p = setup.preset
    lines = [
        "# Grasp model variants (thesis tables 3.5, 3.6, 4.3, 4.4)",
        "",
        "Base grasp (backbone trained from scratch jointly with the readout), mVNeRF grasp (frozen NVS backbone, "
        "pose loss) and mVNeRF dGrasp (frozen, pose + trajectory loss), 1 and 3 source views, all trained on the "
        "same prism-simple demonstrations and grasping in the four simulated scenarios. 1-view models sum their "
        "values over the three views (eq. 3.28). Chapter 3's tables use the default policy (no dGrasp there); "
        "chapter 4's use each model's tuned policy of table 4.2.",
        "",
        "## Scale",
        "",
        report.data_scale(p) + "; trained on prism-simple only",
        report.backbone_scale(p, "1-view and 3-view, prism-simple", epochs=False),
        report.readout_scale(p, "six models; base grasp trains its backbone too"),
        report.grasping_scale(
            p,
            f"{p.compare.default_policy_repeats} (default policy; thesis 4) / {p.compare.grasp_repeats} (tuned; thesis 6)",
            f"`default` or the model's table 4.2 row (`base-grasp-1v`, ...: the files in `{POLICY_DIR}`; "
            "each JSON names its own)",
        ),
        report.vit_line(str(setup.vit_weights) if setup.vit_weights else None),
        "",
        *report.caveat(p),
        "## Results",
        "",
    ]
    for number, metric, policy, title in TABLES:
        thesis = (DEFAULT_POLICY if policy == "default" else TUNED_POLICY)[metric]
        rows = [
            (MODEL_NAMES[m], Path("grasp") / f"{key(*m)}-{policy}.json", thesis[m]) for m in MODEL_NAMES if m in thesis
        ]
        lines += report.table(run_dir, f"Table {number}: {title}", rows, metric)
    for policy in dict.fromkeys(policy for _, _, policy, _ in TABLES):
        models = [(MODEL_NAMES[m], Path("grasp") / f"{key(*m)}-{policy}.json") for m in MODEL_NAMES]
        lines += [f"## Paired comparisons, {policy} policy", "", *paired_report.section(run_dir, models)]
    pictures = ["## Pictures", "", "Grasp-value landscapes around a demonstrated grasp (thesis figure 3.14):", ""]
    for m, name in MODEL_NAMES.items():
        pictures += report.picture(run_dir, run_dir / "grasp" / f"{key(*m)}-landscape" / "landscapes.png", name)
    return report.save_report(run_dir, [*lines, *pictures])
