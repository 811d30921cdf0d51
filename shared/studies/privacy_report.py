"""`privacy.json`, its figure and `report.md` of `study privacy` (see privacy.py).

Against z = 0 of the same backbone, each DP point's paired differences: novel-view PSNR image by
image (clusters: test scenes), probe strict success object by object (clusters: probe scenes), both
with 90 % cluster-bootstrap intervals (the convergence study's). The attack's AUC per scenario has
its own 90 % scene-bootstrap interval; "all" pools the four scenarios' images.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from shared.base.files import atomic_write_json
from shared.evaluation import paired
from shared.evaluation.outcomes import load_episodes
from shared.nerf.membership import ImageLoss, attack
from shared.studies import report
from shared.studies.convergence_report import _no_nan, psnr_gap, strict_gap
from shared.studies.paired_report import gap_cell, interval

if TYPE_CHECKING:
    from shared.studies.privacy import Point, PrivacyStudy


def pooled_attack(result: dict) -> dict:
    """The attack over every scenario's images at once (scenes numbered apart per scenario)."""
    groups: dict[str, list[ImageLoss]] = {"members": [], "non_members": []}
    for k, entry in enumerate(result["scenarios"].values()):
        for side in groups:
            groups[side] += [ImageLoss(1000 * k + x["scene"], x["view"], x["mse"]) for x in entry["losses"][side]]
    return attack(groups["members"], groups["non_members"])


def summarise(c: PrivacyStudy, points: list[Point]) -> dict:
    rows, nvs, episodes = [], {}, {}
    for p in points:
        nvs[p] = json.loads(c.path("points", f"{p.tag}-nvs.json").read_text())
        episodes[p] = load_episodes(c.path("points", f"{p.tag}-probe.json"))
        backbone = json.loads(c.path("backbones", f"{p.tag}.json").read_text())
        attacked = json.loads(c.path("points", f"{p.tag}-attack.json").read_text())
        own = paired.match(episodes[p], episodes[p], "strict_success")
        low, high = paired.rate_interval(own, np.random.default_rng(0))
        base = next(q for q in points if q.backbone == p.backbone and q.noise == 0)
        every = backbone.get("epsilon") or []
        rows.append({
            "backbone": p.backbone, "noise": p.noise, "clip_norm": backbone.get("clip_norm"),
            "epsilon": every[-1] if every else None, "epsilon_per_round": every,
            "psnr": nvs[p]["mean"]["psnr"], "ssim": nvs[p]["mean"]["ssim"],
            "strict_success": float(own.a.mean()), "low": low, "high": high, "objects": int(own.a.size),
            "attack": {**{s: {k: v for k, v in a.items() if k != "losses"} for s, a in attacked["scenarios"].items()},
                       "all": pooled_attack(attacked)},
            "psnr_gap": None if p == base else psnr_gap(nvs[p], nvs[base]),
            "strict_gap": None if p == base else strict_gap(episodes[p], episodes[base]),
        })  # fmt: skip
    result = _no_nan({"delta": 1e-5, "points": rows})
    atomic_write_json(c.path("privacy.json"), result)
    return result


def error_bars(values: list[float], intervals: list[dict]) -> np.ndarray:
    """matplotlib's (2, n) error bars from each value's interval ("low", "high"; none where None)."""
    return np.array(
        [[v - (i["low"] if i["low"] is not None else v), (i["high"] if i["high"] is not None else v) - v]
         for v, i in zip(values, intervals, strict=True)]
    ).T  # fmt: skip


def figure(c: PrivacyStudy, result: dict) -> Path:
    """PSNR, probe strict success and the attack's AUC against the noise multiplier, ε beside each point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for name in sorted({r["backbone"] for r in result["points"]}):
        rows = [r for r in result["points"] if r["backbone"] == name]
        z = [r["noise"] for r in rows]
        axes[0].plot(z, [r["psnr"] for r in rows], "o-", label=name)
        strict = [r["strict_success"] for r in rows]
        axes[1].errorbar(z, strict, yerr=error_bars(strict, rows), fmt="o-", label=name)
        auc = [r["attack"]["all"] for r in rows]
        axes[2].errorbar(
            z, [a["auc"] for a in auc], yerr=error_bars([a["auc"] for a in auc], auc), fmt="o-", label=name
        )
        for r in rows:
            eps = "no DP" if r["epsilon"] is None else f"ε={r['epsilon']:.3g}"
            axes[0].annotate(eps, (r["noise"], r["psnr"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    axes[2].axhline(0.5, color="grey", lw=0.8, ls="--")
    for ax, title in zip(axes, ("novel-view PSNR (dB)", "probe strict success", "membership attack AUC")):
        ax.set_xlabel("noise multiplier z (0: no DP)")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = c.path("privacy.png")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_report(c: PrivacyStudy, points: list[Point]) -> Path:
    result = summarise(c, points)
    png, preset = figure(c, result), c.setup.preset
    lines = [
        "# What differential privacy costs a federation, and what it buys",
        "",
        f"Central DP (the sites clip, the server adds Gaussian noise of std z·C/n to the mean) for {preset.compare.rounds} "
        f"rounds, ε at δ = {result['delta']:g} by Flower's RDP accountant; C per backbone the median update norm of a "
        f"one-round calibration federation without DP (`calibration/`). Probe: policy `{c.policy}` on held-out scenes of "
        "all four scenarios; attack: members are each scenario's first training scenes, non-members as many unseen "
        "scenes rendered alike. Differences are against z = 0 of the same backbone, with 90 % intervals.",
        "",
        *report.point_scale(preset, c.views),
        "## Results: every point",
        "",
        "| backbone | z | C | ε | PSNR | PSNR vs z = 0 [90 %] | strict success [95 %] | strict vs z = 0 [90 %] | attack AUC [90 %] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["points"]:
        ps, st, a = r["psnr_gap"], r["strict_gap"], r["attack"]["all"]
        lines.append(
            f"| {r['backbone']} | {r['noise']:g} | {'-' if r['clip_norm'] is None else format(r['clip_norm'], '.3g')} "
            f"| {'∞' if r['epsilon'] is None else format(r['epsilon'], '.3g')} | {r['psnr']:.2f} "
            f"| {gap_cell(ps)} "
            f"| {r['strict_success']:.2f} {interval(r['low'], r['high'], signed=False)} "
            f"| {gap_cell(st)} "
            f"| {a['auc']:.3f} {interval(a['low'], a['high'], signed=False)} |"
        )
    lines += ["", "Ours from: `privacy.json`", "", f"![privacy]({png.name})", ""]
    return report.save_report(c.run_dir, lines)
