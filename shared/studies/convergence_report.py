"""`convergence.json`, its figure and `report.md` of `study convergence` (see convergence.py)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from shared.base.files import atomic_write_json
from shared.config.presets import Preset
from shared.evaluation import paired
from shared.evaluation.outcomes import load_episodes
from shared.studies import report
from shared.studies.paired_report import interval, size
from shared.studies.reference import BACKBONES

PROBE = "prism-simple"


def site_steps(run_dir: Path, name: str, r: int) -> float:
    """Training steps one site of `name` has made after round `r` (mean over its sites)."""
    if name == "pool":
        return float(r * json.loads((run_dir / "runs" / "pool" / "config.json").read_text())["steps_per_epoch"])
    total = 0.0
    for line in (run_dir / "runs" / name / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        if 1 <= row.get("round", 0) <= r:
            steps = [c["metrics"]["steps"] for c in row["clients"] if c["status"] == "accepted"]
            total += sum(steps) / max(1, len(steps))
    return total


def _tag(name: str, r: int) -> str:
    return f"{name}-r{r:04d}"


def summarise(run_dir: Path, rounds: tuple[int, ...]) -> dict:
    """Every point (PSNR, SSIM, probe strict success with its interval, site steps) and, per round,
    pool-fed - pool and fed - pool on the probe's objects (Holm across the two)."""
    points: dict[str, list[dict]] = {}
    episodes = {}
    for name in BACKBONES:
        points[name] = []
        for r in rounds:
            nvs = json.loads((run_dir / "points" / f"{_tag(name, r)}-nvs.json").read_text())["mean"]
            eps = load_episodes(run_dir / "points" / f"{_tag(name, r)}-probe.json")
            episodes[(name, r)] = eps
            own = paired.match(eps, eps, "strict_success", PROBE)
            low, high = paired.rate_interval(own, np.random.default_rng(0))
            points[name].append(
                {
                    "round": r,
                    "site_steps": site_steps(run_dir, name, r),
                    "psnr": nvs["psnr"],
                    "ssim": nvs["ssim"],
                    "strict_success": float(own.a.mean()),
                    "low": low,
                    "high": high,
                    "objects": int(own.a.size),
                    "scenes": own.scenes,
                }
            )
    versus: dict[str, list[dict]] = {n: [] for n in BACKBONES if n != "pool"}
    for r in rounds:
        family = [
            paired.compare(
                n,
                "pool",
                paired.match(episodes[(n, r)], episodes[("pool", r)], "strict_success", PROBE),
                "strict_success",
                PROBE,
            )
            for n in versus
        ]
        for c in paired.correct(family):
            row = asdict(c)
            versus[c.a].append({"round": r, **{k: row[k] for k in ("difference", "low", "high", "p", "p_holm")}})
            versus[c.a][-1].update(detectable=c.detectable, distinguishable=c.distinguishable)
    result = {
        "rounds": list(rounds),
        "probe": {"scenario": PROBE, "scenes": points["pool"][0]["scenes"], "objects": points["pool"][0]["objects"]},
        "points": points,
        "versus_pool": versus,
        "fed_within_pool_from": within_from(versus["fed"]),
    }
    result = _no_nan(result)  # JSON has no NaN: an interval that could not be had is null
    atomic_write_json(run_dir / "convergence.json", result)
    return result


def _no_nan(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def within_from(rows: list[dict]) -> int | None:
    """The first round from which on every later probed round's interval of the difference holds 0
    (a round without an interval, one probe scene, holds it only if the difference is 0)."""
    first = None
    for row in rows:
        no_interval = row["low"] is None or math.isnan(row["low"])
        held = row["difference"] == 0 if no_interval else row["low"] <= 0 <= row["high"]
        if not held:
            first = None
        elif first is None:
            first = row["round"]
    return first


def in_order(table: dict[str, list[dict]]) -> list[tuple[str, list[dict]]]:
    """A per-backbone table's rows in the comparison's order of backbones."""
    return [(n, table[n]) for n in BACKBONES if n in table]


def figure(run_dir: Path, result: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.engine.plots import save_figure

    fig, axes = plt.subplots(2, 2, figsize=(8, 6), sharey="row")
    for name, rows in result["points"].items():
        for col, x in enumerate(("round", "site_steps")):
            xs = [p[x] for p in rows]
            axes[0, col].plot(xs, [p["psnr"] for p in rows], "o-", label=name)
            ys = np.array([p["strict_success"] for p in rows])
            err = np.array(
                [[y - (p["low"] if p["low"] is not None else y) for y, p in zip(ys, rows)],
                 [(p["high"] if p["high"] is not None else y) - y for y, p in zip(ys, rows)]]
            )  # fmt: skip
            axes[1, col].errorbar(xs, ys, yerr=err, fmt="o-", capsize=3, label=name)
    axes[0, 0].set_ylabel("novel-view PSNR (dB)")
    axes[1, 0].set_ylabel("probe strict success (95 %)")
    axes[1, 0].set_xlabel("round (pool: epoch)")
    axes[1, 1].set_xlabel("training steps of one site")
    axes[0, 0].legend()
    fig.tight_layout()
    return save_figure(fig, run_dir / "convergence.png")


def write_report(run_dir: Path, preset: Preset, views: int, policy: str) -> Path:
    result = json.loads((run_dir / "convergence.json").read_text())
    png = figure(run_dir, result)
    probe, last = result["probe"], result["rounds"][-1]
    lines = [
        "# What federation costs over rounds",
        "",
        "pool (one site, all data), pool-fed (two sites, each all data) and fed (four sites, one scenario each), "
        f"trained to round {last}; at rounds {', '.join(map(str, result['rounds']))} each backbone's novel views "
        f"on the comparison's test views and a {views}-view dGrasp readout trained on it, probed on "
        f"{probe['scenes']} held-out {probe['scenario']} scenes ({probe['objects']} objects, one repeat, the "
        f"same scenes and planner seed for every backbone) with policy `{policy}`. Beyond the thesis, which "
        "reports only the end point.",
        "",
        "## Scale",
        "",
        report.data_scale(preset),
        report.backbone_scale(preset, f"{views}-view; federations: one local epoch per round", epochs=True),
        report.readout_scale(preset, f"dGrasp {views}v, one per point"),
        "",
        *report.caveat(preset),
        "## Results",
        "",
        "| backbone | round | site steps | PSNR | SSIM | probe strict success [95 %] |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in in_order(result["points"]):
        lines += [
            f"| {name} | {p['round']} | {p['site_steps']:.0f} | {p['psnr']:.2f} | {p['ssim']:.3f} "
            f"| {p['strict_success']:.2f} {interval(p['low'], p['high'], signed=False)} |"
            for p in rows
        ]
    lines += [
        "",
        "Intervals: cluster bootstrap over the probe's scenes. Against pool on the same objects (difference "
        "with its interval, exact McNemar p, Holm across the two rows of a round, the smallest detectable "
        "difference at power 0.8):",
        "",
        "| backbone - pool | round | difference [95 %] | McNemar p | Holm p | detectable |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in in_order(result["versus_pool"]):
        lines += [
            f"| {name} - pool | {v['round']} | {v['difference']:+.2f} {interval(v['low'], v['high'])} "
            f"| {v['p']:.3g} | {v['p_holm']:.3g} | {size(v['detectable'])} |"
            for v in rows
        ]
    first = result["fed_within_pool_from"]
    if first is None:
        verdict = f"**fed does not come within the interval of pool by round {last}** on this probe."
    else:
        verdict = (
            f"**fed is within the interval of pool from round {first} on** (every later probed round's interval of "
            "fed - pool holds 0). That says the difference is below what this probe detects (the column "
            "*detectable*), not that it is zero."
        )
    lines += ["", verdict, "", "Ours from: `convergence.json`", "", f"![convergence]({png.name})", ""]
    return report.save_report(run_dir, lines)
