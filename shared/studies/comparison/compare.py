"""The pool / pool-fed / fed comparison (thesis 5.1.2, tables 5.1-5.5; `fedgrasp study federated`,
alias `fedgrasp compare`): its stages and their order, each a resumable `Study` stage.

As the thesis: 1-view backbones by default (`views`), a dGrasp readout with as many views on each
frozen backbone, trained on the same prism-simple demonstrations, and the policy tuned for it
(table 4.2's mVNeRF dGrasp row) with the preset's candidate count and repeats. Beside them, on
the same scenes and repeats (`CompareConfig.baselines`): a planner at uniformly random poses, the
scripted demonstration planner on ground truth (an upper bound), and the `base` grasp model
(no pretrained backbone). Each dGrasp model is diagnosed on held-out scenes (`diagnosis.py`), and
the pool model at earlier checkpoints of its readout and backbone (`learning_curves.py`).

Run directory:
    data/           sites/ (the sites' training data, shared cache), test-*.mcap, grasp-prism-simple.mcap,
                    diagnosis-prism-simple.mcap (held-out demonstrations)
    runs/           pool/ (train-nerf run), pool-fed/ and fed/ (server run dirs), *.toml, *.log
    backbones/      NAME.json: the backbone checkpoint of each of pool, pool-fed, fed
    nvs/            NAME.json per backbone (per scenario and mean), NAME-renders/
    grasp/          NAME/ (train-grasp run), NAME-eval.json, NAME-diagnosis.json, NAME-landscape/,
                    pool-curves.json (+ pool-backbone-STEP/ readouts);
                    random-eval.json, scripted-eval.json (planners without a model), base/ and
                    base-eval.json (the base variant: its own backbone trained with the readout)
    timings.json    wall seconds per stage
    report.md
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.studies.comparison.compare_report import write_report
from shared.studies.comparison.diagnosis import diagnose, render_diagnosis_data
from shared.studies.comparison.learning_curves import learning_curves
from shared.studies.grown_evaluation import KEY as GROWN
from shared.studies.grown_evaluation import grown_preset, stage_suffix
from shared.studies.reference import BACKBONES
from shared.studies.repository_run import check_data, prepare
from shared.studies.stages import (
    DEMO_SEED,
    Setup,
    draw_landscape,
    evaluate_baseline,
    evaluate_grasping,
    evaluate_nvs,
    render_demonstrations,
    render_test_sets,
    reopen_evaluation,
    train_grasp_model,
    train_local_backbone,
)
from shared.studies.study import Study, open_study

MARKER = "compare.json"
FEDERATIONS = {"pool-fed": ["pooled", "pooled"], "fed": list(SCENARIOS)}


@dataclass(kw_only=True)
class Comparison(Study):
    label: ClassVar[str] = "compare"
    setup: Setup
    views: int = 1
    policy: str = "mvnerf-dgrasp-1v"
    base_policy: str = "base-grasp-1v"  # the base model's: the table 4.2 row tuned for it, unless a policy is given
    only: tuple[str, ...] = BACKBONES
    brief: bool = False  # the demo's extent: only pool is diagnosed, no learning curves
    grown: dict[str, int] = field(default_factory=dict)  # scene counts beyond the preset's (grown_evaluation)

    def evaluation(self, name: str, out: Path, fn: Callable[[], dict]) -> dict:
        """`name`'s grasp evaluation stage; one finished with fewer scenes than the setup's grows
        (only its new scenes are played, in a stage of its own name)."""
        reopen_evaluation(self.setup, out)
        return self.stage(f"{name}: grasp evaluation{stage_suffix(self.grown)}", out, fn)


def run_comparison(
    run_dir: Path,
    setup: Setup,
    only: tuple[str, ...],
    resume: bool,
    views: int = 1,
    policy: str | None = None,
    brief: bool = False,
    scenes: tuple[int | None, int | None] = (None, None),
) -> Path:
    """The comparison's stages in order (each skipped when its result exists); returns report.md.
    `policy`: a table 4.2 name or a policy file (default: the row tuned for dGrasp with `views`);
    `brief`: only pool's diagnosis and no learning curves (what `fedgrasp demo` runs); `scenes`:
    the grasping evaluation's prism-simple and other scenes when not the preset's (a finished
    evaluation grows with new scenes: `shared/studies/grown_evaluation.py`)."""
    from shared.config.policy import tuned_policy_name

    base_policy = policy or tuned_policy_name("base", views)
    policy = policy or tuned_policy_name("dgrasp", views)
    preset, grown = grown_preset(setup.preset, run_dir / MARKER, *scenes)
    setup = replace(setup, preset=preset)
    settings = {**setup.settings(), "views": views, "policy": policy}
    open_study(run_dir, MARKER, settings, resume)
    if grown:  # kept beside the settings a resume must match: it may grow them (never shrink)
        atomic_write_json(run_dir / MARKER, {**settings, GROWN: grown})
    prepare(run_dir)  # a run directory cloned elsewhere (a run kept in the repository) is relocated first
    c = Comparison(
        run_dir, setup=setup, views=views, policy=policy, base_policy=base_policy, only=only, brief=brief, grown=grown
    )
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: render_data(c))
    check_data(run_dir, manifest, lambda: render_data(c))  # datasets are not kept in git: rendered again, checked
    held_out = c.path("data", "diagnosis-prism-simple.mcap")  # (a run begun before diagnoses renders it now)
    held_out = Path(manifest.get("diagnosis") or render_diagnosis_data(setup, held_out))
    backbones = {name: train_backbone(c, name, manifest) for name in only}
    repeats, demos = setup.preset.compare.grasp_repeats, Path(manifest["grasp"])
    for name, backbone in backbones.items():
        readout_stages(c, name, backbone, manifest, held_out)
    if "pool" in backbones and curves_wanted(c):
        out = c.path("grasp", "pool-curves.json")
        c.stage(
            "pool: learning curves",
            out,
            lambda: learning_curves(
                setup, views, c.path("grasp", "pool"), c.path("runs", "pool"), demos, policy, held_out, out
            ),
        )
    run_baselines(c, demos, repeats)
    return write_report(run_dir, setup.preset, only, views, policy)


def train_backbone(c: Comparison, name: str, manifest: dict) -> dict:
    """`pool` trained here for as many epochs as the federations have rounds; the others federated."""
    setup = c.setup
    if name == "pool":
        sites = [Path(manifest["sites"][s]) for s in SCENARIOS]
        train = lambda: train_local_backbone(  # noqa: E731
            setup,
            sites,
            c.views,
            c.path("runs", "pool"),
            c.path("backbones", "pool.json"),
            "pool",
            setup.preset.compare.rounds,
        )
    else:
        train = lambda: train_federated(c, name)  # noqa: E731
    return c.stage(f"{name}: backbone", c.path("backbones", f"{name}.json"), train)


def readout_stages(c: Comparison, name: str, backbone: dict, manifest: dict, held_out: Path) -> None:
    """A backbone's novel views, its dGrasp readout, grasping, diagnosis and landscape."""
    setup, views, policy = c.setup, c.views, c.policy
    repeats, demos = setup.preset.compare.grasp_repeats, Path(manifest["grasp"])
    c.stage(
        f"{name}: novel views",
        c.path("nvs", f"{name}.json"),
        lambda: evaluate_nvs(
            backbone, manifest["test"], views, c.path("nvs", f"{name}.json"), c.path("nvs", f"{name}-renders")
        ),
    )
    model = c.stage(
        f"{name}: grasp training",
        c.path("grasp", name, "model.safetensors"),
        lambda: train_grasp_model(setup, demos, "dgrasp", views, backbone, c.path("grasp", name)),
    )
    if name == "pool" and curves_wanted(c):
        keep_curve_checkpoints(c)
    out = c.path("grasp", f"{name}-eval.json")
    c.evaluation(name, out, lambda: evaluate_grasping(setup, model, policy, repeats, out))
    if name == "pool" or not c.brief:
        c.stage(
            f"{name}: diagnosis",
            c.path("grasp", f"{name}-diagnosis.json"),
            lambda: diagnose(setup, model, policy, held_out, c.path("grasp", f"{name}-diagnosis.json")),
        )
    c.stage(
        f"{name}: landscape",
        c.path("grasp", f"{name}-landscape", "landscapes.png"),
        lambda: draw_landscape(model, demos, c.path("grasp", f"{name}-landscape"), f"{name} dGrasp {views}v"),
    )


def curves_wanted(c: Comparison) -> bool:
    curves = c.setup.preset.compare.readout_curve or c.setup.preset.compare.backbone_curve
    return bool(curves) and not c.brief


def keep_curve_checkpoints(c: Comparison) -> None:
    """Name the pool runs' checkpoints the learning curves will read (and each run's last, which
    `checkpoint_at` measures fractions by) in grasp/pool-curve-checkpoints.json: a run kept in the
    repository commits the checkpoints a result names (shared/studies/repository_run.py), so a
    fresh clone still has them when the curves stage runs."""
    from shared.studies.comparison.learning_curves import checkpoint_at

    cfg, kept = c.setup.preset.compare, set()
    for run, fractions in ((c.path("grasp", "pool"), cfg.readout_curve), (c.path("runs", "pool"), cfg.backbone_curve)):
        for fraction in (*fractions, 1.0):
            kept.add(str(checkpoint_at(run, fraction)[0]))
    atomic_write_json(
        c.path("grasp", "pool-curve-checkpoints.json"), {"for": "pool: learning curves", "checkpoints": sorted(kept)}
    )


def run_baselines(c: Comparison, demos: Path, repeats: int) -> None:
    """The rows beside the backbones: random and scripted planners, and the base grasp model."""
    setup = c.setup
    for name in setup.preset.compare.baselines:
        out = c.path("grasp", f"{name}-eval.json")
        if name == "base":
            model = c.stage(
                "base: grasp training",
                c.path("grasp", "base", "model.safetensors"),
                lambda: train_grasp_model(setup, demos, "base", c.views, None, c.path("grasp", "base")),
            )
            c.evaluation("base", out, lambda: evaluate_grasping(setup, model, c.base_policy, repeats, out))
        else:
            c.evaluation(name, out, lambda: evaluate_baseline(setup, name, repeats, out))


def render_data(c: Comparison) -> dict:
    """The sites' training data (seed 0; `pooled` = the four files), test sets and the grasp set."""
    from scenarios.site_data import site_datasets

    # absolute: the manifest is committed with the run and relocated by path (repository_run.prepare), and a run
    # directory given relative to the working folder would otherwise leave paths that depend on it
    data, setup = c.path("data").resolve(), c.setup
    sites = {s: str(site_datasets(s, setup.preset, 0, data / "sites", setup.ycb_root)[0]) for s in SCENARIOS}
    tests = render_test_sets(setup, data)
    grasp = render_demonstrations(setup, data / "grasp-prism-simple.mcap", DEMO_SEED)
    diagnosis = render_diagnosis_data(setup, data / "diagnosis-prism-simple.mcap")
    manifest = {"sites": sites, "test": tests, "grasp": grasp, "diagnosis": diagnosis}
    atomic_write_json(c.path("data", "manifest.json"), manifest)
    return manifest


def train_federated(c: Comparison, name: str) -> dict:
    from shared.studies.comparison.federation_processes import run_federation

    c.path("runs").mkdir(parents=True, exist_ok=True)
    final = run_federation(
        c.setup,
        name,
        FEDERATIONS[name],
        c.views,
        c.path("data", "sites"),
        c.path("runs", name),
        c.path("runs", f"{name}.log"),
    )
    out = {
        "checkpoint": str(final),
        "kind": name,
        "views": c.views,
        "sites": len(FEDERATIONS[name]),
        "rounds": c.setup.preset.compare.rounds,
    }
    atomic_write_json(c.path("backbones", f"{name}.json"), out)
    return out
