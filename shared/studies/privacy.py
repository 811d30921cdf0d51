"""`fedgrasp study privacy`: what central differential privacy (shared/federation/privacy.py) costs
pool-fed and fed, and what it buys against a membership-inference attack (beyond the thesis).

Every point is a federation of the comparison's round count W on the comparison's data (`--data-from`
a comparison, or rendered here as it would be), at a noise multiplier z of `compare.privacy_noise`.
z = 0 is the federation without DP: with `--data-from`, the comparison's own model and readout,
reused. The clip norm C of each backbone is chosen before any DP run, from training updates only:
the median update norm of round 1 of its federation without DP (every round log records the
norms): read from the reused comparison's round log where it has them, else from that round run
alone on the same sites. Each point then gets:

- ε after every round at δ = 1e-5 (its round log; Flower's RDP accountant, server/privacy.py);
- novel views on the test sets, image by image (paired against z = 0 of the same backbone);
- a grasp probe: a dGrasp readout trained on the backbone, then strict success on the convergence
  study's held-out probe scenes with the comparison's policy (paired against z = 0);
- the membership-inference attack (shared/nerf/membership.py) in each scenario: the first
  `attack_scenes` scenes of that scenario's training set (every site holding it trained on them)
  against as many unseen scenes rendered alike (seed `ATTACK_SEED`).

Run directory:
    data/          manifest.json, attack/ (the unseen scenes per scenario)
    calibration/   {backbone}.json (its norms and C; {backbone}/: that round, where it ran here)
    runs/          {backbone}-z{z}/ federations (z = 0 only without a comparison to reuse)
    backbones/     {tag}.json          points/  {tag}-nvs.json, {tag}/, {tag}-probe.json, {tag}-attack.json
    privacy.json, privacy.png, report.md, timings.json
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.federation.privacy import Privacy
from shared.studies.measured_point import MeasuringStudy, measure, reused_model
from shared.studies.stages import Setup
from shared.studies.study import open_study

BACKBONES = ("pool-fed", "fed")
DELTA = 1e-5
ATTACK_SEED = 4000  # the unseen scenes' render seed: no training, test, probe or tuning scene shares it


@dataclass(frozen=True)
class Point:
    backbone: str
    noise: float

    @property
    def tag(self) -> str:
        return f"{self.backbone}-z{self.noise:g}"


@dataclass(kw_only=True)
class PrivacyStudy(MeasuringStudy):
    label: ClassVar[str] = "privacy"


def run_privacy(run_dir: Path, setup: Setup, resume: bool, data_from: Path | None = None, views: int = 1) -> Path:
    """The study's stages in order (each skipped when its result exists); returns report.md."""
    from shared.studies.convergence import Convergence, checked_data, comparison_policy, data
    from shared.studies.privacy_report import write_report
    from shared.studies.repository_run import prepare

    if 0 not in setup.preset.compare.privacy_noise:
        raise UserError("the privacy study's noise multipliers must hold 0, the reference every other is paired with")
    policy = comparison_policy(data_from, views)
    settings = {"study": "privacy", **setup.settings(), "views": views, "policy": policy, "delta": DELTA}
    open_study(run_dir, "study.json", {**settings, "data_from": str(data_from) if data_from else None}, resume)
    c = PrivacyStudy(run_dir, setup=setup, views=views, policy=policy, comparison=data_from)
    borrowed = Convergence(run_dir, setup=setup, views=views, policy=policy, comparison=data_from)
    prepare(run_dir)  # a run directory cloned elsewhere (kept in the repository) is relocated first
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: data(borrowed, data_from))
    checked_data(borrowed, manifest)  # the comparison's (or this study's) datasets rendered again where missing
    unseen = c.stage("attack data", c.path("data", "attack", "manifest.json"), lambda: attack_data(c))
    points = [Point(b, z) for b in BACKBONES for z in setup.preset.compare.privacy_noise]
    for b in BACKBONES:
        clip = c.stage(f"{b}: clip norm", c.path("calibration", f"{b}.json"), lambda: calibrate(c, b, manifest))
        for p in (p for p in points if p.backbone == b):
            point_stages(c, p, manifest, unseen, clip["clip_norm"])
    return write_report(c, points)


def attack_data(c: PrivacyStudy) -> dict:
    """The unseen scenes of each scenario, rendered as its training set is (cameras, views, size)."""
    from scenarios.dataset import RenderJob, render_dataset

    folder, preset = c.path("data", "attack"), c.setup.preset
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for s in SCENARIOS:
        path = folder / f"{s}-seed{ATTACK_SEED}-n{preset.compare.attack_scenes}.mcap"
        if not path.exists():
            scenes = preset.compare.attack_scenes
            render_dataset(
                RenderJob(s, path, preset, seed=ATTACK_SEED, scenes=scenes, demos=False, ycb_root=c.setup.ycb_root)
            )
        out[s] = str(path)
    atomic_write_json(c.path("data", "attack", "manifest.json"), out)
    return out


def sites_of(backbone: str) -> list[str]:
    from shared.studies.comparison.compare import FEDERATIONS

    return list(FEDERATIONS[backbone])


def sites_dir(manifest: dict) -> Path:
    """Where the sites find their training sets (the comparison's, or this study's own)."""
    return Path(next(iter(manifest["sites"].values()))).parent


def calibrate(c: PrivacyStudy, backbone: str, manifest: dict) -> dict:
    """C for `backbone`: the median norm of the updates of round 1 of its federation without DP: read
    from the reused comparison's round log where it recorded them (round 1 of the same federation,
    same sites, seeds and schedule), else run that round alone."""
    from shared.studies.comparison.federation_processes import run_federation

    theirs = Path(c.comparison) / "runs" / backbone if c.comparison is not None else None
    logged = accepted_norms(theirs / "metrics.jsonl") if theirs is not None else []
    if theirs is not None and logged:
        norms, source = logged, str(theirs)
    else:
        run = c.path("calibration", backbone)
        run.parent.mkdir(parents=True, exist_ok=True)
        w = c.setup.preset.compare.rounds  # round 1 as a W-round run has it (warm-up and drop as there)
        run_federation(c.setup, f"{backbone}-calibration", sites_of(backbone), c.views, sites_dir(manifest), run,
                       c.path("calibration", f"{backbone}.log"), rounds=1, schedule=(w, w))  # fmt: skip
        norms, source = accepted_norms(run / "metrics.jsonl"), str(run)
    if not norms:
        raise UserError(f"the {backbone} calibration round recorded no update norms ({source}/metrics.jsonl)")
    out = {"backbone": backbone, "norms": norms, "clip_norm": statistics.median(norms), "rule": "median update norm",
           "round_1_of": source}  # fmt: skip
    atomic_write_json(c.path("calibration", f"{backbone}.json"), out)
    return out


def accepted_norms(metrics: Path) -> list[float]:
    """The update norms of round 1's accepted sites in a round log (none: no log, or one from before
    the norms were recorded)."""
    if not metrics.is_file():
        return []
    lines = [json.loads(s) for s in metrics.read_text().splitlines() if s.strip()]
    first: dict = next((ln for ln in lines if ln.get("round") == 1), {"clients": []})
    return [x["update_norm"] for x in first["clients"] if x.get("status") == "accepted" and "update_norm" in x]


def point_stages(c: PrivacyStudy, p: Point, manifest: dict, unseen: dict, clip: float) -> None:
    """The point's federation, novel views, readout, probe and attack."""
    reuse = reused(c, p)
    backbone = c.stage(
        f"{p.tag}: backbone",
        c.path("backbones", f"{p.tag}.json"),
        lambda: reuse["backbone"] if reuse else federate(c, p, clip, manifest),
    )
    measure(c, p.tag, backbone, manifest, reuse["readout"] if reuse else None)
    attack = c.path("points", f"{p.tag}-attack.json")
    c.stage(f"{p.tag}: attack", attack, lambda: attack_point(backbone, manifest, unseen, c.setup, attack))


def reused(c: PrivacyStudy, p: Point) -> dict | None:
    """The comparison's own model and readout for z = 0 (None: no comparison, or a DP point)."""
    out = c.path("backbones", f"{p.tag}.json")
    return reused_model(c.comparison, p.backbone, c.views, out) if p.noise == 0 else None


def federate(c: PrivacyStudy, p: Point, clip: float, manifest: dict) -> dict:
    from shared.studies.comparison.federation_processes import run_federation

    privacy = Privacy("central", p.noise, clip, DELTA) if p.noise > 0 else Privacy()
    c.path("runs").mkdir(parents=True, exist_ok=True)
    final = run_federation(c.setup, p.tag, sites_of(p.backbone), c.views, sites_dir(manifest), c.path("runs", p.tag),
                           c.path("runs", f"{p.tag}.log"), privacy=privacy)  # fmt: skip
    rounds = [json.loads(line) for line in (c.path("runs", p.tag, "metrics.jsonl")).read_text().splitlines()]
    out = {
        "checkpoint": str(final),
        "kind": p.backbone,
        "views": c.views,
        "sites": len(sites_of(p.backbone)),
        "rounds": c.setup.preset.compare.rounds,
        "noise": p.noise,
        "clip_norm": clip if p.noise > 0 else None,
        "epsilon": [r["privacy"]["epsilon"] for r in rounds if "privacy" in r],
    }
    atomic_write_json(c.path("backbones", f"{p.tag}.json"), out)
    return out


def attack_point(backbone: dict, manifest: dict, unseen: dict, setup: Setup, out: Path) -> dict:
    """The membership-inference attack in each scenario on the point's final global model."""
    import dataclasses

    import torch

    from shared.nerf.build import default_device
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.membership import attack, image_losses

    device, scenes = default_device(), setup.preset.compare.attack_scenes
    model, _ = load_backbone(Path(backbone["checkpoint"]), device)
    result: dict = {"checkpoint": backbone["checkpoint"], "scenes": scenes, "scenarios": {}}
    with torch.no_grad():
        for s in SCENARIOS:
            members = image_losses(model, Path(manifest["sites"][s]), scenes, device)
            others = image_losses(model, Path(unseen[s]), scenes, device)
            result["scenarios"][s] = {
                **attack(members, others),
                "losses": {"members": [dataclasses.asdict(x) for x in members],
                           "non_members": [dataclasses.asdict(x) for x in others]},
            }  # fmt: skip
    atomic_write_json(out, result)
    return result
