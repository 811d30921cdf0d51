"""What federation costs over rounds (`fedgrasp study convergence`; beyond the thesis, which gives
only the end point): pool, pool-fed and fed trained for the preset's last convergence round, and
at each of its `convergence_rounds` the backbone of that round measured twice: novel-view PSNR /
SSIM on the comparison's test views, and the strict success of a dGrasp readout trained on it
(same demonstrations, steps and policy as the comparison) on a fixed held-out probe set.

The probe is prism-simple scenes of the evaluation stream at `PROBE_SCENE_SEED`, a seed no test
table, diagnosis or tuning uses: it is for the curve, the comparison's test scenes are for the
table. Every backbone is probed on the same scenes with the same planner seed, so fed and pool are
compared object by object (`shared.evaluation.paired`) at each round.

Rounds and epochs: one round is one local epoch at every site, so after r rounds pool (one site,
all data) and each pool-fed site have made r epochs over all four scenarios and each fed site r
epochs over its one scenario (a quarter of the steps). The report plots both axes: rounds and
each site's training steps.

Run directory:
    data/       sites/, test-*.mcap, grasp-prism-simple.mcap (or those of `--data-from`'s comparison)
    runs/       pool/ (train-nerf, a checkpoint every epoch), pool-fed/ and fed/ (server run dirs)
    backbones/  NAME.json (the last round's checkpoint)
    points/     NAME-rRRRR-nvs.json, NAME-rRRRR/ (the readout), NAME-rRRRR-probe.json (+ episodes)
    convergence.json, convergence.png, report.md, timings.json
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.evaluation import seed_streams
from shared.studies.reference import BACKBONES
from shared.studies.stages import (
    DEMO_SEED,
    Setup,
    evaluate_nvs,
    render_demonstrations,
    render_test_sets,
    train_grasp_model,
    train_local_backbone,
)
from shared.studies.study import Study, open_study

PROBE_SCENE_SEED = seed_streams.PROBE  # the probe's scenes: a stream of their own (seed_streams)
PROBE_SCENARIO = "prism-simple"
MARKER = "convergence-study.json"


@dataclass(kw_only=True)
class Convergence(Study):
    label: ClassVar[str] = "convergence"
    setup: Setup
    views: int = 1
    policy: str = "mvnerf-dgrasp-1v"

    @property
    def rounds(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.setup.preset.compare.convergence_rounds)))


def run_convergence(run_dir: Path, setup: Setup, resume: bool, data_from: Path | None = None, views: int = 1) -> Path:
    """The study's stages in order (each skipped when its result exists); returns report.md."""
    from shared.config.policy import tuned_policy_name
    from shared.studies.convergence_report import summarise, write_report

    rounds = setup.preset.compare.convergence_rounds
    if not rounds or min(rounds) < 1:
        raise UserError(f"the {setup.preset.name} preset has no convergence rounds")
    policy = tuned_policy_name("dgrasp", views)
    settings = {
        **setup.settings(),
        "views": views,
        "policy": policy,
        "data_from": str(data_from) if data_from else None,
    }
    open_study(run_dir, MARKER, settings, resume)
    c = Convergence(run_dir, setup=setup, views=views, policy=policy)
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: data(c, data_from))
    for name in BACKBONES:
        c.stage(f"{name}: backbone", c.path("backbones", f"{name}.json"), functools.partial(train, c, name, manifest))
        for r in c.rounds:
            point_stages(c, name, r, manifest)
    c.stage("summary", c.path("convergence.json"), lambda: summarise(c.run_dir, c.rounds))
    return write_report(c.run_dir, setup.preset, views, policy)


def data(c: Convergence, data_from: Path | None) -> dict:
    """The sites' training data, the novel-view test sets and the demonstrations: a comparison's
    (`data_from`, its `data/manifest.json`, for the same preset) or rendered here as it would."""
    if data_from is not None:
        path = Path(data_from) / "data" / "manifest.json"
        marker = Path(data_from) / "compare.json"
        if not path.exists() or not marker.exists():
            raise UserError(f"--data-from {data_from}: not a comparison's run directory (no data/manifest.json)")
        if json.loads(marker.read_text()).get("preset") != c.setup.preset.name:
            raise UserError(f"--data-from {data_from}: that comparison ran another preset than {c.setup.preset.name}")
        got = json.loads(path.read_text())
        manifest = {k: got[k] for k in ("sites", "test", "grasp")}
    else:
        from scenarios.site_data import site_datasets

        folder, setup = c.path("data"), c.setup
        sites = {s: str(site_datasets(s, setup.preset, 0, folder / "sites", setup.ycb_root)[0]) for s in SCENARIOS}
        tests = render_test_sets(setup, folder)
        grasp = render_demonstrations(setup, folder / "grasp-prism-simple.mcap", DEMO_SEED)
        manifest = {"sites": sites, "test": tests, "grasp": grasp}
    atomic_write_json(c.path("data", "manifest.json"), manifest)
    return manifest


def train(c: Convergence, name: str, manifest: dict) -> dict:
    """A backbone to the last round: pool locally with a checkpoint every epoch, the others federated
    (every round's weights are kept by the server)."""
    last = c.rounds[-1]
    if name == "pool":
        sites = [Path(manifest["sites"][s]) for s in SCENARIOS]
        return train_local_backbone(
            c.setup,
            sites,
            c.views,
            c.path("runs", "pool"),
            c.path("backbones", "pool.json"),
            "pool",
            last,
            epoch_checkpoints=True,
        )
    from shared.studies.comparison.compare import FEDERATIONS
    from shared.studies.comparison.federation_processes import run_federation

    sites_dir = Path(next(iter(manifest["sites"].values()))).parent
    c.path("runs").mkdir(parents=True, exist_ok=True)
    final = run_federation(
        c.setup,
        name,
        FEDERATIONS[name],
        c.views,
        sites_dir,
        c.path("runs", name),
        c.path("runs", f"{name}.log"),
        rounds=last,
    )
    out = {"checkpoint": str(final), "kind": name, "views": c.views, "sites": len(FEDERATIONS[name]), "rounds": last}
    atomic_write_json(c.path("backbones", f"{name}.json"), out)
    return out


def checkpoint_at(run_dir: Path, name: str, r: int, last: int) -> Path:
    """The backbone of `name` after round (pool: epoch) `r`."""
    if name == "pool":
        run = run_dir / "runs" / "pool"
        if r == last:
            return run / "model.safetensors"
        per_epoch = int(json.loads((run / "config.json").read_text())["steps_per_epoch"])
        path = run / "checkpoints" / f"step-{r * per_epoch:07d}.safetensors"
    else:
        path = run_dir / "runs" / name / "rounds" / f"round-{r:04d}.safetensors"
    if not path.exists():
        raise UserError(f"{name} has no checkpoint of round {r} ({path})")
    return path


def point_stages(c: Convergence, name: str, r: int, manifest: dict) -> None:
    """Novel views, a readout and the probe of one backbone at round `r`."""
    tag = f"{name}-r{r:04d}"
    backbone = {"checkpoint": str(checkpoint_at(c.run_dir, name, r, c.rounds[-1]))}
    c.stage(
        f"{name} round {r}: novel views",
        c.path("points", f"{tag}-nvs.json"),
        lambda: evaluate_nvs(
            backbone, manifest["test"], c.views, c.path("points", f"{tag}-nvs.json"), c.path("points", f"{tag}-renders")
        ),
    )
    model = c.stage(
        f"{name} round {r}: grasp training",
        c.path("points", tag, "model.safetensors"),
        lambda: train_grasp_model(c.setup, Path(manifest["grasp"]), "dgrasp", c.views, backbone, c.path("points", tag)),
    )
    out = c.path("points", f"{tag}-probe.json")
    c.stage(f"{name} round {r}: probe", out, lambda: evaluate_probe(c.setup, model, c.policy, out))


def evaluate_probe(setup: Setup, grasp_model: Path, policy: str, out: Path) -> dict:
    """Strict success on the probe scenes (one repeat: new scenes tell more than repeats of the same)."""
    from shared.config.policy import load_policy_config
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.journal import EpisodeJournal
    from shared.evaluation.model_planner import model_planner_factory
    from shared.evaluation.outcomes import save_evaluation
    from shared.evaluation.workers import resolve_workers
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    p = setup.preset
    model, _ = load_grasp_model(grasp_model, default_device())
    cfg = load_policy_config(policy, p.policy)
    settings = {
        "grasp_model": str(grasp_model),
        "policy_name": policy,
        "policy": cfg.to_dict(),
        "scenes": {PROBE_SCENARIO: p.compare.probe_scenes},
        "scene_seed": PROBE_SCENE_SEED,
        "repeats": 1,
        "width": p.render.width,
        "height": p.render.height,
    }
    journal = EpisodeJournal(out.with_name(out.name + ".episodes.jsonl"), settings)
    result = evaluate_scenarios(
        [PROBE_SCENARIO],
        p.compare.probe_scenes,
        1,
        model_planner_factory(model, cfg),
        0,
        width=p.render.width,
        height=p.render.height,
        ycb_root=setup.ycb_root,
        scene_seed=PROBE_SCENE_SEED,
        journal=journal,
        workers=resolve_workers(setup.workers, p.compare.probe_scenes - len(journal)),
    )
    result["settings"] = settings
    save_evaluation(out, result)
    journal.remove()
    return result
