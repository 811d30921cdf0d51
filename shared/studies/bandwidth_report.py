"""`bandwidth.json`, its figure and `report.md` of `study bandwidth` (see bandwidth.py).

Against `none`, each codec's paired differences: novel-view PSNR image by image (clusters: test
scenes) and probe strict success object by object (clusters: probe scenes), with 90 %
cluster-bootstrap intervals (the convergence study's). The codec named is the one that sends the
fewest bytes among those whose PSNR is within 0.5 dB of `none`: the 90 % interval of the
difference above -0.5 (a one-sided test of non-inferiority at 0.05).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from shared.base.files import atomic_write_json
from shared.evaluation import paired
from shared.evaluation.outcomes import load_episodes
from shared.studies import report
from shared.studies.convergence_report import _no_nan, psnr_gap, strict_gap
from shared.studies.paired_report import gap_cell, interval
from shared.studies.privacy_report import error_bars

if TYPE_CHECKING:
    from shared.studies.bandwidth import BandwidthStudy, Point

PSNR_MARGIN = 0.5  # dB: "keeps PSNR within 0.5 dB of uncompressed"


def summarise(c: BandwidthStudy, points: list[Point]) -> dict:
    rows, nvs, episodes = [], {}, {}
    for p in points:
        nvs[p] = json.loads(c.path("points", f"{p.tag}-nvs.json").read_text())
        episodes[p] = load_episodes(c.path("points", f"{p.tag}-probe.json"))
        sent = json.loads(c.path("points", f"{p.tag}-wire.json").read_text())
        own = paired.match(episodes[p], episodes[p], "strict_success")
        low, high = paired.rate_interval(own, np.random.default_rng(0))
        base = points[0]
        rows.append({
            "codec": p.codec, "pushed_per_site": sent["pushed_per_site"], "wire": sent,
            "psnr": nvs[p]["mean"]["psnr"], "ssim": nvs[p]["mean"]["ssim"],
            "strict_success": float(own.a.mean()), "low": low, "high": high, "objects": int(own.a.size),
            "psnr_gap": None if p == base else psnr_gap(nvs[p], nvs[base]),
            "strict_gap": None if p == base else strict_gap(episodes[p], episodes[base]),
        })  # fmt: skip
    reference = rows[0]["pushed_per_site"]
    for r in rows:
        r["bytes_ratio"] = r["pushed_per_site"] / reference
    kept = [r for r in rows[1:] if r["psnr_gap"]["low90"] is not None and r["psnr_gap"]["low90"] > -PSNR_MARGIN]
    chosen = min(kept, key=lambda r: r["pushed_per_site"])["codec"] if kept else None
    result = _no_nan({"margin_psnr": PSNR_MARGIN, "points": rows, "fewest_bytes_within_margin": chosen})
    atomic_write_json(c.path("bandwidth.json"), result)
    return result


def figure(c: BandwidthStudy, result: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["points"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    mb = [r["pushed_per_site"] / 1e6 for r in rows]
    axes[0].plot(mb, [r["psnr"] for r in rows], "o")
    strict = [r["strict_success"] for r in rows]
    axes[1].errorbar(mb, strict, yerr=error_bars(strict, rows), fmt="o")
    for r, x in zip(rows, mb, strict=True):
        axes[0].annotate(r["codec"], (x, r["psnr"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    for ax, title in zip(axes, ("novel-view PSNR (dB)", "probe strict success"), strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("MB each site pushed per round (the proxy's count)")
        ax.set_title(title)
    fig.tight_layout()
    out = c.path("bandwidth.png")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_report(c: BandwidthStudy, points: list[Point]) -> Path:
    result = summarise(c, points)
    png, preset = figure(c, result), c.setup.preset
    chosen = result["fewest_bytes_within_margin"]
    lines = [
        "# What fed's sites send, and what it costs",
        "",
        f"fed ({preset.compare.rounds} rounds, four sites of one scenario each), each point its sites' update codec; bytes "
        "as the server's proxy counted the replies' pushes; probe: policy "
        f"`{c.policy}` on held-out scenes of all four scenarios. Differences against `none`, with 90 % intervals.",
        "",
        *report.point_scale(preset, c.views),
        "## Results: every codec",
        "",
        "| codec | pushed per site per round | of none | PSNR | PSNR vs none [90 %] | strict success [95 %] | strict vs none [90 %] |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["points"]:
        ps, st = r["psnr_gap"], r["strict_gap"]
        lines.append(
            f"| `{r['codec']}` | {r['pushed_per_site'] / 1e3:,.0f} KB | {r['bytes_ratio']:.3f} | {r['psnr']:.2f} "
            f"| {gap_cell(ps)} "
            f"| {r['strict_success']:.2f} {interval(r['low'], r['high'], signed=False)} "
            f"| {gap_cell(st)} |"
        )
    lines += [
        "",
        f"**Fewest bytes within {PSNR_MARGIN} dB of `none`: "
        + (f"`{chosen}`**." if chosen else "none of the codecs** (no interval lies above the margin)."),
        "",
        "Ours from: `bandwidth.json`",
        "",
        f"![bandwidth]({png.name})",
        "",
    ]
    return report.save_report(c.run_dir, lines)
