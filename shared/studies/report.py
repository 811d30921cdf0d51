"""`report.md` of a comparison: the thesis's tables 5.1-5.5 for our backbones, with the thesis's
numbers beside ours, the scale stated plainly, wall times and pictures. Every number comes from
a JSON file of the run directory, named under its table."""

from __future__ import annotations

import json
from pathlib import Path

from shared.compare.reference import TABLES, THESIS
from shared.presets import Preset
from shared.scenario_names import SCENARIOS

NVS = {"psnr", "ssim", "lpips"}


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _fmt(value, metric: str) -> str:
    if value is None:
        return "n/a"
    return (
        f"{value:.2f}" if metric == "psnr" or metric in ("strict_success", "lifted_with_recovery") else f"{value:.3f}"
    )


def ours(run_dir: Path, backbone: str, metric: str) -> tuple[list, str]:
    """Our values for SCENARIOS + mean, and the file they come from."""
    if metric in NVS:
        src = Path("nvs") / f"{backbone}.json"
        data = _load(run_dir / src)
        if data is None:
            return [None] * 5, str(src)
        return [data["scenarios"].get(s, {}).get(metric) for s in SCENARIOS] + [data["mean"].get(metric)], str(src)
    src = Path("grasp") / f"{backbone}-eval.json"
    data = _load(run_dir / src)
    if data is None:
        return [None] * 5, str(src)
    cell = lambda e: None if e is None else e[metric]["mean"]  # noqa: E731
    return [cell(data["scenarios"].get(s)) for s in SCENARIOS] + [cell(data["mean"])], str(src)


def table(run_dir: Path, backbones: tuple[str, ...], number: str, metric: str, title: str) -> list[str]:
    lines = [
        f"### Table {number}: {title}",
        "",
        "| backbone | source | " + " | ".join(SCENARIOS) + " | mean |",
        "|---|---|" + "---:|" * 5,
    ]
    sources = []
    for b in backbones:
        values, src = ours(run_dir, b, metric)
        sources.append(src)
        lines.append(f"| {b} | ours | " + " | ".join(_fmt(v, metric) for v in values) + " |")
        lines.append(f"| {b} | thesis | " + " | ".join(_fmt(v, metric) for v in THESIS[metric][b]) + " |")
    lines += ["", "Ours from: " + ", ".join(f"`{s}`" for s in sources), ""]
    return lines


def scale(preset: Preset) -> list[str]:
    r, c, g = preset.render, preset.compare, preset.grasp
    return [
        f"- preset `{preset.name}`: {r.width}x{r.height} images, {r.views_per_scene} views per training scene, "
        f"{r.train_scenes} training scenes per scenario (the thesis: 640x480, 50 views, 626), "
        f"{r.test_scenes} test scene(s) per scenario (thesis: 80)",
        f"- backbones: {c.rounds} rounds = {c.rounds} local epochs (thesis: 1600); field width {preset.nerf.field.width}, "
        f"ViT {preset.nerf.encoder.vit.depth} blocks of width {preset.nerf.encoder.vit.dim} (thesis: ViT-B), "
        "ViT from random initialisation unless pretrained weights were given",
        f"- grasp readout: dGrasp 1v, {g.steps} steps of batch {g.batch_size}, {g.negatives} negatives "
        f"(thesis: 3200 epochs of 512 scenes, batch 16, 191 negatives)",
        f"- simulated grasping: {c.grasp_scenes} scene(s) per scenario x {c.grasp_repeats} policy seed(s), "
        f"{preset.policy.candidates} candidates x {preset.policy.steps} steps (thesis: 20 scenes, 8000 x 32)",
    ]


def curves(run_dir: Path, backbones: tuple[str, ...]) -> Path | None:
    """Training loss per epoch (pool) and per round (federations) in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.plots import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.2))
    drawn = False
    for b in backbones:
        path = run_dir / "runs" / b / "metrics.jsonl"
        if not path.exists():
            continue
        lines = [json.loads(s) for s in path.read_text().splitlines() if s.strip()]
        if b == "pool":
            by_epoch: dict[int, list[float]] = {}
            for ln in lines:
                by_epoch.setdefault(int(ln["epoch"]), []).append(ln["loss"])
            xs = [e + 1 for e in sorted(by_epoch)]
            ys = [sum(by_epoch[e]) / len(by_epoch[e]) for e in sorted(by_epoch)]
        else:
            pts = [
                (
                    ln["round"],
                    sum(c["loss"] * c["num-examples"] for c in ln["clients"] if c["status"] == "accepted")
                    / max(1, sum(c["num-examples"] for c in ln["clients"] if c["status"] == "accepted")),
                )
                for ln in lines
                if ln["round"] > 0
            ]
            xs, ys = [p[0] for p in pts], [p[1] for p in pts]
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


def write_report(run_dir: Path, preset: Preset, backbones: tuple[str, ...]) -> Path:
    from shared.files import atomic_write_bytes

    lines = [
        "# pool / pool-fed / fed comparison",
        "",
        "Three mVNeRF backbones trained on the same scenes: `pool` (one site, all data), `pool-fed` (two sites, "
        "each all data) and `fed` (four sites, one scenario each), then a 1-view dGrasp readout on each frozen "
        "backbone (same prism-simple demonstrations) and the same policy in the four simulated scenarios "
        "(thesis 5.1.2).",
        "",
        "## Scale",
        "",
        *scale(preset),
        "",
    ]
    if preset.name != "paper":
        lines += [
            f"**At the `{preset.name}` preset these numbers are not meaningful science**: the models, data and "
            "training are far smaller than the thesis's, so they show that the pipeline runs end to end, not how "
            "the backbones compare. The thesis's numbers are printed beside ours for orientation only.",
            "",
        ]
    nvs = _load(run_dir / "nvs" / f"{backbones[0]}.json") if backbones else None
    if nvs and nvs.get("lpips_unavailable"):
        lines += [f"LPIPS: not computed ({nvs['lpips_unavailable']}).", ""]
    lines += ["## Results", ""]
    for number, metric, title in TABLES:
        lines += table(run_dir, backbones, number, metric, title)
    lines += _wall_time(_load(run_dir / "timings.json") or {}) + _pictures(run_dir, backbones)
    path = run_dir / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def _wall_time(timings: dict[str, float]) -> list[str]:
    return [
        "## Wall time",
        "",
        "| stage | seconds |",
        "|---|---:|",
        *[f"| {k} | {v:.0f} |" for k, v in timings.items()],
        f"| total | {sum(timings.values()):.0f} |",
        "",
        "From `timings.json` (stages skipped on a resume keep their first time).",
        "",
    ]


def _pictures(run_dir: Path, backbones: tuple[str, ...]) -> list[str]:
    lines = ["## Pictures", ""]
    plot = curves(run_dir, backbones)
    if plot is not None:
        lines += ["Training curves:", "", f"![training curves]({plot.name})", ""]
    for b in backbones:
        renders = sorted((run_dir / "nvs" / f"{b}-renders").glob("*.png"))[:2]
        for png in renders:
            lines += [
                f"{b}: rendering | depth | ground truth ({png.stem})",
                "",
                f"![{b}]({png.relative_to(run_dir)})",
                "",
            ]
        land = run_dir / "grasp" / f"{b}-landscape" / "landscapes.png"
        if land.exists():
            lines += [
                f"{b}: grasp-value landscape around a demonstrated grasp",
                "",
                f"![{b} landscape]({land.relative_to(run_dir)})",
                "",
            ]
    return lines


def tables_text(run_dir: Path) -> str:
    """The report's tables, for printing at the end of `make demo`."""
    text = (run_dir / "report.md").read_text()
    start = text.find("## Results")
    end = text.find("## Pictures")
    return text[start : end if end > 0 else None].strip()
