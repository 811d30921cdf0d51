"""`report.md` of the federated comparison: thesis tables 5.1-5.5 for our backbones with the
thesis's numbers beside ours, table 5.6 as reference only, the scale, pictures, wall times."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

from shared.config.policy import policy_path
from shared.config.presets import Preset
from shared.studies import paired_report, report
from shared.studies.comparison.diagnosis_report import diagnosis, learning_curves
from shared.studies.reference import REAL_WORLD, TABLES, THESIS


def write_report(run_dir: Path, preset: Preset, backbones: tuple[str, ...], views: int, policy: str) -> Path:
    settings = report.load(run_dir / "compare.json") or {}
    lines = [
        "# pool / pool-fed / fed comparison",
        "",
        "Three mVNeRF backbones trained on the same scenes: `pool` (one site, all data), `pool-fed` (two sites, "
        "each all data, each its own sampling seed) and `fed` (four sites, one scenario each), then a "
        f"{views}-view dGrasp readout on each frozen backbone (same prism-simple demonstrations) and the same "
        "policy in the four simulated scenarios (thesis 5.1.2; the thesis compares 1-view backbones).",
        "",
        "## Scale",
        "",
        report.data_scale(preset),
        report.backbone_scale(preset, f"{views}-view; federations: one local epoch per round", epochs=True),
        report.readout_scale(preset, f"dGrasp {views}v"),
        report.grasping_scale(preset, str(preset.compare.grasp_repeats), f"`{policy}`"),
        report.vit_line(settings.get("vit_weights")),
        report.initial_weights(run_dir, backbones),
        "",
        *report.caveat(preset),
    ]
    if backbones:
        lines += report.lpips_note(report.load(run_dir / "nvs" / f"{backbones[0]}.json"))
    lines += [f"Policy: `{policy}`, from `{policy_path(policy)}`.", "", "## Results", ""]
    for number, metric, title in TABLES:
        source = "nvs/{}.json" if metric in report.NVS else "grasp/{}-eval.json"
        rows: list[tuple[str, Path, tuple | None]] = [(b, Path(source.format(b)), THESIS[metric][b]) for b in backbones]
        if metric in report.GRASP:
            rows += [(BASELINE_LABELS[n], Path(source.format(n)), None) for n in preset.compare.baselines]
        lines += report.table(run_dir, f"Table {number}: {title}", rows, metric, column="backbone", spread=True)
    lines += [*BASELINE_NOTE, *paired_section(run_dir, backbones, preset.compare.baselines)]
    lines += [*diagnosis(run_dir, backbones), *learning_curves(run_dir), *real_world(backbones)]
    return report.save_report(run_dir, [*lines, *_pictures(run_dir, backbones)])


BASELINE_LABELS = {
    "random": "random poses (no model)",
    "scripted": "scripted (ground truth)",
    "base": "base grasp (own backbone)",
}
BASELINE_NOTE = [
    "Beside the backbones, on the same scenes and repeats: *random poses* draws each attempt's grasp from the "
    "policy's own initial distribution (uniform in the workspace, uniform rotation; a model below it is a bug); "
    "*scripted* is the demonstration planner on the simulator's ground truth (true poses and shapes, each "
    "candidate tried in simulation before it commits): an upper bound of the gripper and scenes, not a "
    "competitor; *base grasp* is the thesis's base model, its backbone trained from scratch with the readout "
    "(its own table 4.2 policy unless a policy was given). Cells: mean ± std over the policy's repeats.",
    "",
]


def paired_section(run_dir: Path, backbones: tuple[str, ...], baselines: tuple[str, ...]) -> list[str]:
    """Intervals for every grasp evaluation; the pairs compared are the backbones among themselves
    and each backbone against the base model (random and scripted are references, not rivals)."""
    models = [(b, Path(f"grasp/{b}-eval.json")) for b in (*backbones, *baselines)]
    pairs = list(itertools.combinations(backbones, 2))
    pairs += [(b, "base") for b in backbones if "base" in baselines]
    return paired_report.section(run_dir, models, pairs)


def real_world(backbones: tuple[str, ...]) -> list[str]:
    return [
        "### Table 5.6: real-world grasp success (reference only)",
        "",
        "The thesis's robot grasped 14 real objects 10 times each per policy. **Not reproducible in simulation**: "
        "no number of ours belongs here.",
        "",
        "| backbone | thesis, real world |",
        "|---|---:|",
        *[f"| {b} | {REAL_WORLD[b]} % |" for b in backbones],
        "",
    ]


def curves(run_dir: Path, backbones: tuple[str, ...]) -> Path | None:
    """Training loss per epoch (pool) and per round (federations) in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.engine.plots import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.2))
    drawn = False
    for b in backbones:
        path = run_dir / "runs" / b / "metrics.jsonl"
        if not path.exists():
            continue
        lines = [json.loads(s) for s in path.read_text().splitlines() if s.strip()]
        xs, ys = _pool_curve(lines) if b == "pool" else _round_curve(lines)
        ax.plot(xs, ys, "o-", label=b)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("epoch (pool) / round (federations)")
    ax.set_ylabel("training loss (coarse + fine MSE)")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, run_dir / "training-curves.png")


def _pool_curve(lines: list[dict]) -> tuple[list[int], list[float]]:
    by_epoch: dict[int, list[float]] = {}
    for ln in lines:
        by_epoch.setdefault(int(ln["epoch"]), []).append(ln["loss"])
    return [e + 1 for e in sorted(by_epoch)], [sum(by_epoch[e]) / len(by_epoch[e]) for e in sorted(by_epoch)]


def _round_curve(lines: list[dict]) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for ln in lines:
        accepted = [c["metrics"] for c in ln["clients"] if c["status"] == "accepted"]
        if ln["round"] > 0:
            xs.append(ln["round"])
            ys.append(
                sum(c["loss"] * c["num-examples"] for c in accepted) / max(1, sum(c["num-examples"] for c in accepted))
            )
    return xs, ys


def _pictures(run_dir: Path, backbones: tuple[str, ...]) -> list[str]:
    lines = ["## Pictures", ""]
    plot = curves(run_dir, backbones)
    if plot is not None:
        lines += ["Training curves:", "", f"![training curves]({plot.name})", ""]
    for b in backbones:
        lines += report.renders(run_dir, run_dir / "nvs" / f"{b}-renders", b)
        land = run_dir / "grasp" / f"{b}-landscape" / "landscapes.png"
        lines += report.picture(run_dir, land, f"{b}: grasp-value landscape around a demonstrated grasp")
    return lines
