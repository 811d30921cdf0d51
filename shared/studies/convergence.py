"""What federation costs over rounds (`fedgrasp study convergence`; beyond the thesis, which gives
only end points): for each budget of R rounds in the preset's `convergence_rounds`, the backbone a
user with that budget gets from pool, pool-fed and fed, measured twice: novel-view PSNR / SSIM per
test image (the primary curve), and the strict success of a dGrasp readout trained on it exactly
as the comparison trains one, probed with the comparison's policy on held-out scenes of all four
scenarios (the probe's own seed stream, never test scenes), paired to pool object by object.

Budgets are real runs (`shared.studies.budgets`): one trunk per backbone and seed trains without
the learning-rate drop, its warm-up that of the comparison's round count W; budget R branches
from it at the last round before R's drop and runs the rest with the drop. The trunk is trained in
segments, one per budget (to the branch round of each, in order), and each segment's result names
the checkpoint its branch starts from, so the commit loop keeps it (a fresh clone can branch).
With `--data-from` a comparison, the W-round budget of seed 0 *is* the comparison's model and
readout (the same data, seeds and schedule): they are reused, not trained again.

Seeds: fed at every budget with `convergence_seeds` federation seeds (0, 1, ...), pool-fed and pool
with seed 0 at every budget and the others at the first and last budget (the seed spread where
the curve starts and ends). Margins are stated before any run (`MARGINS`): each budget's
difference to pool is *equivalent* when its 90 % interval lies inside the margin, *worse* when it
excludes 0 on the bad side, else *undecided* (`convergence_report.verdict`).

Run directory:
    data/       manifest.json (a comparison's data, or rendered here as the comparison would)
    runs/       NAME-sS/trunk (a run without a drop), NAME-sS/bRRRR (the budget's branch)
    trunks/     NAME-sS-rKKKK.json (a trunk segment: the checkpoint at round KKKK)
    backbones/  NAME-sS-rRRRR.json;  points/ TAG-nvs.json, TAG/ (readout), TAG-probe.json
    convergence.json, convergence.png, report.md, timings.json, commits.json
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.nerf.schedule import EpochSchedule
from shared.studies.measured_point import MeasuringStudy, measure
from shared.studies.reference import BACKBONES
from shared.studies.repository_run import check_data, prepare
from shared.studies.stages import DEMO_SEED, Setup, render_demonstrations, render_test_sets
from shared.studies.study import open_study

MARKER = "convergence-study.json"
MARGINS = {"psnr": 0.5, "strict_success": 0.10}  # equivalence margins, fixed before any run


@dataclass(frozen=True)
class Point:
    backbone: str
    seed: int
    budget: int

    @property
    def tag(self) -> str:
        return f"{self.backbone}-s{self.seed}-r{self.budget:04d}"


def plan(budgets: tuple[int, ...], seeds: int) -> list[Point]:
    """Every (backbone, seed, budget) the study measures, in the order it trains them."""
    out = []
    for name in BACKBONES:
        for seed in range(seeds):
            every = name == "fed" or seed == 0
            out += [Point(name, seed, r) for r in budgets if every or r in (budgets[0], budgets[-1])]
    return out


@dataclass(kw_only=True)
class Convergence(MeasuringStudy):
    label: ClassVar[str] = "convergence"

    @property
    def budgets(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.setup.preset.compare.convergence_rounds)))

    @property
    def reference(self) -> int:
        """W: the comparison's round count, whose warm-up every trunk and branch has."""
        return self.setup.preset.compare.rounds


def run_convergence(run_dir: Path, setup: Setup, resume: bool, data_from: Path | None = None, views: int = 1) -> Path:
    """The study's stages in order (each skipped when its result exists); returns report.md."""
    from shared.studies.convergence_report import summarise, write_report

    cc = setup.preset.compare
    if not cc.convergence_rounds or min(cc.convergence_rounds) < 1:
        raise UserError(f"the {setup.preset.name} preset has no convergence rounds")
    policy = comparison_policy(data_from, views)
    settings = {
        **setup.settings(),
        "views": views,
        "policy": policy,
        "data_from": str(data_from) if data_from else None,
    }
    settings |= {"budgets": sorted(set(cc.convergence_rounds)), "seeds": cc.convergence_seeds, "margins": MARGINS}
    open_study(run_dir, MARKER, settings, resume)
    prepare(run_dir)  # a run directory cloned elsewhere (kept in the repository) is relocated first
    c = Convergence(run_dir, setup=setup, views=views, policy=policy, comparison=data_from)
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: data(c, data_from))
    checked_data(c, manifest)
    planned = planned_seconds(c, plan(c.budgets, cc.convergence_seeds), manifest)
    if planned is not None:
        more = extended({"budget": cc.convergence_extension}, cc.convergence_seeds)
        longer = planned_seconds(c, plan(c.budgets, cc.convergence_seeds) + more, manifest) if more else None
        planned["with_extension_s"] = longer["total_s"] if longer else None
        atomic_write_json(c.path("plan.json"), planned)
        print(f"convergence: about {planned['total_s'] / 3600:.1f} h of machine time planned ({planned['basis']})"
              + (f"; {longer['total_s'] / 3600:.1f} h if it goes on to {cc.convergence_extension} rounds" if longer else ""))  # fmt: skip
    points = plan(c.budgets, cc.convergence_seeds)
    for p in points:
        point_stages(c, p, manifest)
    extension = c.stage("extension", c.path("extension.json"), lambda: decide_extension(c, points))
    points += extended(extension, cc.convergence_seeds)
    for p in points[len(plan(c.budgets, cc.convergence_seeds)) :]:
        point_stages(c, p, manifest)
    c.stage("summary", c.path("convergence.json"), lambda: summarise(c.run_dir, points))
    return write_report(c.run_dir, setup.preset, views, policy)


def decide_extension(c: Convergence, points: list[Point]) -> dict:
    """Whether the study goes on to the preset's `convergence_extension` budget: where fed is not yet
    equivalent to pool in PSNR (the primary curve) at the last budget measured."""
    from shared.studies.convergence_report import summarise

    out = extension_of(
        summarise(c.run_dir, points, write=False)["gaps"], c.budgets[-1], c.setup.preset.compare.convergence_extension
    )
    atomic_write_json(c.path("extension.json"), out)
    return out


def extension_of(gaps: list[dict], last: int, budget: int | None) -> dict:
    """The extension decision from the gaps: `budget` where fed - pool's PSNR verdict at `last` is not
    *equivalent*, else None."""
    verdict = next((g["psnr"]["verdict"] for g in gaps if (g["a"], g["b"], g["budget"]) == ("fed", "pool", last)), None)
    go = budget is not None and budget > last and verdict != "equivalent"
    return {"budget": budget if go else None, "fed_pool_psnr_verdict_at_last_budget": verdict, "last_budget": last}


def extended(extension: dict, seeds: int) -> list[Point]:
    """The extension budget's points: fed with every seed, pool and pool-fed with seed 0 (none without one)."""
    r = extension.get("budget")
    if r is None:
        return []
    return [Point("pool", 0, r), Point("pool-fed", 0, r), *(Point("fed", s, r) for s in range(seeds))]


def comparison_policy(data_from: Path | None, views: int) -> str:
    """The comparison's policy (its compare.json), or the one a comparison would use by default."""
    from shared.config.policy import tuned_policy_name

    marker = Path(data_from) / "compare.json" if data_from is not None else None
    if marker is not None and marker.is_file():
        return str(json.loads(marker.read_text())["policy"])
    return tuned_policy_name("dgrasp", views)


def checked_data(c: Convergence, manifest: dict) -> None:
    """The datasets, which git does not keep, rendered again where missing and checked against the
    recorded scene hashes: the comparison's (by the comparison's own code) or this study's."""
    if c.comparison is None:
        check_data(c.run_dir, manifest, lambda: data(c, None))
        return
    from shared.studies.comparison.compare import Comparison, render_data

    comparison = Path(c.comparison).resolve()  # its manifest, when rendered again, keeps absolute paths
    prepare(comparison)
    theirs = Comparison(comparison, setup=c.setup, views=c.views, policy=c.policy)
    check_data(comparison, json.loads((comparison / "data" / "manifest.json").read_text()), lambda: render_data(theirs))


def data(c: Convergence, data_from: Path | None) -> dict:
    """The sites' training data, the novel-view test sets and the demonstrations: a comparison's
    (`data_from`, its `data/manifest.json`, for the same preset) or rendered here as it would."""
    if data_from is not None:
        path = Path(data_from) / "data" / "manifest.json"
        marker = Path(data_from) / "compare.json"
        if not path.exists() or not marker.exists():
            raise UserError(f"--data-from {data_from}: not a comparison's run directory (no data/manifest.json)")
        theirs = json.loads(marker.read_text())
        if theirs.get("preset") != c.setup.preset.name:
            raise UserError(f"--data-from {data_from}: that comparison ran another preset than {c.setup.preset.name}")
        ours = c.setup.settings()["vit_weights"]
        if theirs.get("vit_weights") != ours:  # its models are reused: they must have started alike
            raise UserError(
                f"--data-from {data_from}: that comparison's ViT weights ({theirs.get('vit_weights')}) are not these ({ours})"
            )
        got = json.loads(path.read_text())
        manifest = {k: got[k] for k in ("sites", "test", "grasp")}
    else:
        from scenarios.site_data import site_datasets

        folder, setup = c.path("data").resolve(), c.setup  # absolute, as the comparison's (render_data)
        sites = {s: str(site_datasets(s, setup.preset, 0, folder / "sites", setup.ycb_root)[0]) for s in SCENARIOS}
        tests = render_test_sets(setup, folder)
        grasp = render_demonstrations(setup, folder / "grasp-prism-simple.mcap", DEMO_SEED)
        manifest = {"sites": sites, "test": tests, "grasp": grasp}
    atomic_write_json(c.path("data", "manifest.json"), manifest)
    return manifest


def point_stages(c: Convergence, p: Point, manifest: dict) -> None:
    """The budget's backbone (reused, or branched from its trunk), its novel views, readout and probe."""
    from shared.studies.convergence_budgets import budget_backbone, reused, trunk_stage

    tag, reuse = p.tag, reused(c, p)
    done = c.path("backbones", f"{tag}.json").exists()
    at = 0 if reuse is not None or done else trunk_stage(c, p, manifest)
    backbone = c.stage(
        f"{tag}: backbone", c.path("backbones", f"{tag}.json"), lambda: budget_backbone(c, p, manifest, reuse, at)
    )
    measure(c, tag, backbone, manifest, reuse["readout"] if reuse else None)


def trunk_schedule(c: Convergence) -> EpochSchedule:
    return EpochSchedule(c.reference, None)


def planned_seconds(c: Convergence, points: list[Point], manifest: dict) -> dict | None:
    """The study's machine time, stated before it runs, from the comparison's measured stage costs
    (its `timings.json`: seconds per round of each backbone, per readout, per novel-view evaluation,
    per probe episode); None without a comparison to measure from."""
    from shared.evaluation.outcomes import load_episodes
    from shared.studies.convergence_budgets import branch_point

    if c.comparison is None or not (Path(c.comparison) / "timings.json").is_file():
        return None
    t = json.loads((Path(c.comparison) / "timings.json").read_text())
    eval_file = Path(c.comparison) / "grasp" / "pool-eval.json"
    if "pool: grasp evaluation" not in t or not eval_file.is_file():
        return None
    per_round = {n: t[f"{n}: backbone"] / c.reference for n in BACKBONES}
    evaluated = sum(v for k, v in t.items() if k.startswith("pool: grasp evaluation"))  # and its growths
    per_episode = evaluated / max(1, len(load_episodes(eval_file)))
    nvs = min(v for k, v in t.items() if k.endswith(": novel views"))
    trunk: dict[tuple[str, int], int] = {}
    rounds = readouts = 0.0
    for p in points:
        if p.seed == 0 and p.budget == c.reference:  # the comparison's own model (`convergence_budgets.reused`)
            continue
        at = branch_point(c, p, manifest)
        trunk[(p.backbone, p.seed)] = max(trunk.get((p.backbone, p.seed), 0), at)
        rounds += (p.budget - at) * per_round[p.backbone]
        readouts += t["pool: grasp training"]
    rounds += sum(k * per_round[name] for (name, _), k in trunk.items())
    probes = len(points) * len(SCENARIOS) * c.setup.preset.compare.probe_scenes * per_episode
    parts = {"backbones_s": rounds, "readouts_s": readouts, "novel_views_s": len(points) * nvs, "probes_s": probes}
    return {**parts, "total_s": sum(parts.values()), "basis": f"stage costs of {c.comparison}/timings.json"}
