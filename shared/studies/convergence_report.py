"""`convergence.json`, its figure and `report.md` of `study convergence` (see convergence.py).

Per budget, each gap is a paired difference with its 90 % cluster-bootstrap interval: novel-view
PSNR image by image (clusters: test scenes), probe strict success object by object (clusters:
probe scenes). The gaps: fed - pool (what federating costs), pool-fed - pool (averaging at all,
on the same data) and fed - pool-fed (sites that hold different data), all at federation seed 0;
every other seed's point is set beside it as the seed spread. A verdict against the margin stated
in advance (`convergence.MARGINS`): *equivalent* when the interval lies inside +-margin, *worse*
when it lies below 0, *better* when above 0 and not inside the margin, else *undecided*.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from shared.base.files import atomic_write_json
from shared.config.presets import Preset
from shared.evaluation import paired
from shared.evaluation.outcomes import load_episodes
from shared.studies import report
from shared.studies.convergence import MARGINS, Point
from shared.studies.paired_report import gap_cell, interval
from shared.studies.reference import BACKBONES

GAPS = (("fed", "pool"), ("pool-fed", "pool"), ("fed", "pool-fed"))


def site_steps(run_dir: Path, p: Point) -> float:
    """Training steps one site of the point's backbone has made in its budget (mean over its sites)."""
    backbone = json.loads((run_dir / "backbones" / f"{p.tag}.json").read_text())
    final = Path(backbone["checkpoint"])
    if p.backbone == "pool":
        config = final.parent / "config.json"
        return float(p.budget * json.loads(config.read_text())["steps_per_epoch"])
    total = 0.0
    for line in (final.parents[1] / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        if 1 <= row.get("round", 0) <= p.budget:
            steps = [c["metrics"]["steps"] for c in row["clients"] if c["status"] == "accepted"]
            total += sum(steps) / max(1, len(steps))
    return total


def verdict(low: float | None, high: float | None, margin: float) -> str:
    """The verdict of a difference (higher is better) from its 90 % interval."""
    if low is None or high is None or math.isnan(low) or math.isnan(high):
        return "undecided"
    if -margin < low and high < margin:
        return "equivalent"
    if high < 0:
        return "worse"
    return "better" if low > 0 else "undecided"


def psnr_gap(a: dict, b: dict) -> dict:
    """a - b in PSNR image by image on the same test images, with its 90 % interval and verdict (SSIM's
    difference and interval beside it, under "ssim")."""
    key = lambda i: (i["scenario"], i["scene"], i["target"])  # noqa: E731
    ib = {key(i): i for i in b["images"]}
    shared = [i for i in a["images"] if key(i) in ib]
    scenes: dict[tuple, int] = {}
    cluster = np.array([scenes.setdefault(key(i)[:2], len(scenes)) for i in shared], dtype=np.int64)
    gaps = {}
    for metric in ("psnr", "ssim"):
        pairs = paired.Pairs(
            np.array([i[metric] for i in shared]), np.array([ib[key(i)][metric] for i in shared]), cluster
        )
        _, _, _, low, high = paired.difference_intervals(pairs, np.random.default_rng(0))
        gaps[metric] = {"difference": float(np.mean(pairs.a - pairs.b)), "low90": low, "high90": high}
    verdict_psnr = verdict(gaps["psnr"]["low90"], gaps["psnr"]["high90"], MARGINS["psnr"])
    return {**gaps["psnr"], "verdict": verdict_psnr, "ssim": gaps["ssim"], "images": len(shared), "scenes": len(scenes)}


def strict_gap(a: list, b: list) -> dict:
    """a - b in probe strict success, object by object over all four scenarios, with its 90 % interval."""
    pairs = paired.match(a, b, "strict_success")
    c = paired.compare("a", "b", pairs, "strict_success", "all")
    out: dict[str, float | int | str] = {"difference": c.difference, "low90": c.low90, "high90": c.high90}
    out |= {"objects": c.objects, "p": c.p}
    out |= {"scenes": c.scenes, "verdict": verdict(c.low90, c.high90, MARGINS["strict_success"])}
    return out


def summarise(run_dir: Path, points: list[Point], write: bool = True) -> dict:
    """Every point's PSNR, SSIM, strict success (95 % interval), site steps; per budget the gaps at seed 0."""
    rows, nvs, episodes = [], {}, {}
    for p in points:
        nvs[p] = json.loads((run_dir / "points" / f"{p.tag}-nvs.json").read_text())
        episodes[p] = load_episodes(run_dir / "points" / f"{p.tag}-probe.json")
        own = paired.match(episodes[p], episodes[p], "strict_success")
        low, high = paired.rate_interval(own, np.random.default_rng(0))
        rows.append({
            "backbone": p.backbone, "seed": p.seed, "budget": p.budget, "site_steps": site_steps(run_dir, p),
            "psnr": nvs[p]["mean"]["psnr"], "ssim": nvs[p]["mean"]["ssim"], "strict_success": float(own.a.mean()),
            "low": low, "high": high, "objects": int(own.a.size), "scenes": own.scenes,
        })  # fmt: skip
    budgets = sorted({p.budget for p in points})
    gaps = []
    for r in budgets:
        for a, b in GAPS:
            pa, pb = Point(a, 0, r), Point(b, 0, r)
            if pa in nvs and pb in nvs:
                gaps.append({"budget": r, "a": a, "b": b, "psnr": psnr_gap(nvs[pa], nvs[pb]),
                             "strict_success": strict_gap(episodes[pa], episodes[pb])})  # fmt: skip
    result = _no_nan({
        "budgets": budgets, "margins": MARGINS, "points": rows, "gaps": gaps,
        "fed_equivalent_from": {m: first_equivalent(gaps, m) for m in ("psnr", "strict_success")},
    })  # fmt: skip
    if write:
        atomic_write_json(run_dir / "convergence.json", result)
    return result


def first_equivalent(gaps: list[dict], metric: str) -> int | None:
    """The first budget at which fed - pool is equivalent within the margin (None: at none)."""
    return next((g["budget"] for g in gaps if (g["a"], g["b"]) == ("fed", "pool") and g[metric]["verdict"] == "equivalent"), None)  # fmt: skip


def _no_nan(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def figure(run_dir: Path, result: dict) -> Path:
    """PSNR and strict success against budget and against one site's steps (every seed's point,
    seed 0 joined by lines), and the two gaps to pool with their 90 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.engine.plots import save_figure

    fig, axes = plt.subplots(3, 2, figsize=(8, 9))
    for name in BACKBONES:
        rows = [p for p in result["points"] if p["backbone"] == name]
        for col, x in enumerate(("budget", "site_steps")):
            for row, metric in enumerate(("psnr", "strict_success")):
                main = [p for p in rows if p["seed"] == 0]
                line = axes[row, col].plot([p[x] for p in main], [p[metric] for p in main], "o-", label=name)[0]
                other = [p for p in rows if p["seed"] != 0]
                axes[row, col].plot([p[x] for p in other], [p[metric] for p in other], "x", color=line.get_color())
    for col, metric in enumerate(("psnr", "strict_success")):
        ax = axes[2, col]
        for a, b in (("fed", "pool"), ("pool-fed", "pool")):
            g = [x for x in result["gaps"] if (x["a"], x["b"]) == (a, b)]
            d = np.array([x[metric]["difference"] for x in g])
            lo = np.array([x[metric]["low90"] if x[metric]["low90"] is not None else np.nan for x in g])
            hi = np.array([x[metric]["high90"] if x[metric]["high90"] is not None else np.nan for x in g])
            ax.errorbar([x["budget"] for x in g], d, yerr=[d - lo, hi - d], fmt="o-", capsize=3, label=f"{a} - {b}")
        m = result["margins"][metric]
        ax.axhspan(-m, m, color="0.9", zorder=0)
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_ylabel(f"{'PSNR (dB)' if metric == 'psnr' else 'strict success'}: gap, 90 %")
        ax.set_xlabel("budget (rounds)")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("novel-view PSNR (dB)")
    axes[1, 0].set_ylabel("probe strict success")
    axes[1, 1].set_xlabel("training steps of one site")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, run_dir / "convergence.png")


def write_report(run_dir: Path, preset: Preset, views: int, policy: str) -> Path:
    result = json.loads((run_dir / "convergence.json").read_text())
    png = figure(run_dir, result)
    budgets, margins = result["budgets"], result["margins"]
    lines = [
        "# What federation costs over rounds",
        "",
        f"For each budget ({', '.join(map(str, budgets))} rounds; pool: epochs) the backbone a user with that budget "
        "gets, each a real run (branched from a trunk before the budget's learning-rate drop: "
        f"`shared/studies/budgets.py`): novel views on the comparison's test views, and a {views}-view dGrasp readout "
        f"trained on it, probed with policy `{policy}` on held-out scenes of all four scenarios (one repeat, the same "
        "scenes and planner seed for every backbone). Margins stated before the run: PSNR "
        f"±{margins['psnr']} dB, strict success ±{margins['strict_success']}.",
        "",
        *report.point_scale(preset, views),
        "## Gaps to pool, per budget (federation seed 0; 90 % intervals)",
        "",
        "| budget | gap | PSNR difference [90 %] | verdict | strict success difference [90 %] | objects | verdict |",
        "|---:|---|---:|---|---:|---:|---|",
    ]
    for g in result["gaps"]:
        ps, st = g["psnr"], g["strict_success"]
        lines.append(
            f"| {g['budget']} | {g['a']} - {g['b']} | {gap_cell(ps)} "
            f"| {ps['verdict']} | {gap_cell(st)} | {st['objects']} "
            f"| {st['verdict']} |"
        )
    lines += ["", *_first(result), "", "## Every point", ""]
    lines += ["| backbone | seed | budget | site steps | PSNR | SSIM | strict success [95 %] |"]
    lines += ["|---|---:|---:|---:|---:|---:|---:|"]
    lines += [
        f"| {p['backbone']} | {p['seed']} | {p['budget']} | {p['site_steps']:.0f} | {p['psnr']:.2f} | {p['ssim']:.3f} "
        f"| {p['strict_success']:.2f} {interval(p['low'], p['high'], signed=False)} |"
        for p in result["points"]
    ]
    lines += ["", "Ours from: `convergence.json`", "", f"![convergence]({png.name})", ""]
    return report.save_report(run_dir, lines)


def _first(result: dict) -> list[str]:
    out = []
    for metric, what in (("psnr", "novel-view PSNR"), ("strict_success", "probe strict success")):
        first = result["fed_equivalent_from"][metric]
        out.append(
            f"- {what}: **fed is equivalent to pool from a budget of {first} rounds** (the first budget whose 90 % "
            "interval of fed - pool lies inside the margin)."
            if first is not None
            else f"- {what}: **fed is equivalent to pool at no budget measured** (up to {result['budgets'][-1]} rounds)."
        )
    return out
