"""What every study's `report.md` shares: tables of our numbers beside the thesis's (every "ours"
row names the JSON file it comes from), the scale in words, the wall times, writing the file."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from shared.config.presets import Preset
from shared.config.scenario_names import SCENARIOS

NVS = ("psnr", "ssim", "lpips")
GRASP = ("strict_success", "lifted_with_recovery")
Values = list[float | None]  # one per scenario of SCENARIOS, then the mean


def load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def fmt(value: float | None, metric: str) -> str:
    if value is None:
        return "n/a"
    return f"{value:.2f}" if metric == "psnr" or metric in GRASP else f"{value:.3f}"


def ours(run_dir: Path, source: Path, metric: str) -> Values:
    """Our values of `metric` from a novel-view JSON (stages.evaluate_nvs) or a grasp-evaluation
    JSON (stages.evaluate_grasping), for SCENARIOS and the mean; n/a where the file is missing."""
    data = load(run_dir / source)
    if data is None:
        return [None] * (len(SCENARIOS) + 1)
    if metric in NVS:
        return [data["scenarios"].get(s, {}).get(metric) for s in SCENARIOS] + [data["mean"].get(metric)]
    cell = lambda e: None if e is None else e[metric]["mean"]  # noqa: E731
    return [cell(data["scenarios"].get(s)) for s in SCENARIOS] + [cell(data["mean"])]


def spread_cells(run_dir: Path, source: Path, metric: str) -> list[str]:
    """A grasp metric's cells as "mean ± std over the repeats" (just the mean for one repeat)."""
    data = load(run_dir / source)
    if data is None:
        return ["n/a"] * (len(SCENARIOS) + 1)
    entries = [data["scenarios"].get(s) for s in SCENARIOS] + [data["mean"]]
    repeats = int(data.get("settings", {}).get("repeats", 1))
    cell = lambda e: f"{e[metric]['mean']:.2f} ± {e[metric]['std']:.2f}" if repeats > 1 else f"{e[metric]['mean']:.2f}"  # noqa: E731
    return [cell(e) if e is not None else "n/a" for e in entries]


def table(
    run_dir: Path,
    title: str,
    rows: Sequence[tuple[str, Path, tuple | None]],
    metric: str,
    column: str = "model",
    spread: bool = False,
) -> list[str]:
    """A markdown table: per (label, our JSON file, thesis values or None) an "ours" and a "thesis"
    row; with `spread`, grasp cells show the standard deviation over the policy's repeats."""
    lines = [
        f"### {title}",
        "",
        f"| {column} | source | " + " | ".join(SCENARIOS) + " | mean |",
        "|---|---|" + "---:|" * (len(SCENARIOS) + 1),
    ]
    for label, source, thesis in rows:
        if spread and metric in GRASP:
            cells = spread_cells(run_dir, source, metric)
        else:
            cells = [fmt(v, metric) for v in ours(run_dir, source, metric)]
        lines.append(f"| {label} | ours | " + " | ".join(cells) + " |")
        if thesis is not None:
            lines.append(f"| {label} | thesis | " + " | ".join(fmt(v, metric) for v in thesis) + " |")
    lines += ["", "Ours from: " + ", ".join(f"`{source}`" for _, source, _ in rows), ""]
    return lines + (noise_note(run_dir, [source for _, source, _ in rows]) if spread and metric in GRASP else [])


def noise_note(run_dir: Path, sources: Sequence[Path]) -> list[str]:
    """What the ± of a grasp cell is, and where the noise is judged instead."""
    if all(load(run_dir / s) is None for s in sources):
        return []
    return [
        "The ± is the standard deviation over the policy's repeats on the same scenes: it measures the policy's "
        "sampling only, not the choice of scenes. Whether two cells differ is read from the intervals and paired "
        "comparisons below, never from the ±.",
        "",
    ]


def data_scale(preset: Preset) -> str:
    r = preset.render
    return (
        f"- preset `{preset.name}`: {r.width}x{r.height} images, {r.views_per_scene} views per training scene, "
        f"{r.train_scenes} training scenes per scenario (the thesis: 640x480, 50 views, 512-626), "
        f"{r.test_scenes} test scene(s) per scenario (thesis: 80)"
    )


def backbone_scale(preset: Preset, views: str, epochs: bool) -> str:
    """The backbones' size and training length: epochs (= federated rounds; thesis 1600) or, for
    chapter 3's backbones, the preset's steps (thesis 500k)."""
    e = preset.nerf.encoder
    length = (
        f"{preset.compare.rounds} epochs (thesis: 1600)"
        if epochs
        else f"{preset.nerf_train.steps} steps of batch {preset.nerf_train.batch_size} (thesis: 500k of batch 8)"
    )
    return (
        f"- backbones ({views}): {length}; field width {preset.nerf.field.width}, "
        f"ViT {e.vit.depth} blocks of width {e.vit.dim} (thesis: ViT-B/16, ImageNet weights)"
    )


def readout_scale(preset: Preset, what: str) -> str:
    g = preset.grasp
    return (
        f"- grasp readouts ({what}): {g.steps} steps of batch {g.batch_size}, {g.negatives} negatives, "
        f"trajectory loss summed over {g.perturbations} perturbed poses per pose pair "
        f"(thesis: 3200 epochs of 512 scenes, batch 16, 191 negatives, eq. 4.3 over 32)"
    )


def point_scale(preset: Preset, views: int) -> list[str]:
    """The Scale section of a study whose points are federations measured alike
    (shared/studies/measured_point.py): data, backbones, readouts and the preset's caveat."""
    return [
        "## Scale",
        "",
        data_scale(preset),
        backbone_scale(preset, f"{views}-view; federations: one local epoch per round", epochs=True),
        readout_scale(preset, f"dGrasp {views}v, one per point"),
        "",
        *caveat(preset),
    ]


def grasping_scale(preset: Preset, repeats: str, policy: str) -> str:
    c = preset.compare
    scenes = (
        f"{c.grasp_scenes} scene(s) per scenario"
        if c.other_grasp_scenes is None
        else f"{c.grasp_scenes} prism-simple scene(s), {c.other_grasp_scenes} in each other scenario"
    )
    return (
        f"- simulated grasping: {scenes} x {repeats} policy run(s), "
        f"{preset.policy.candidates} candidates, policy {policy} (thesis: 20 scenes, 8000 candidates)"
    )


def vit_line(vit_weights: str | None) -> str:
    if vit_weights:
        return f"- ViT initial weights: `{vit_weights}` (path and sha256 in every checkpoint's sidecar)"
    return (
        "- ViT initial weights: none given (`--vit-weights`): random initialisation, unlike the thesis's ImageNet ViT"
    )


def initial_weights(run_dir: Path, backbones: tuple[str, ...]) -> str:
    """Which ViT weights each backbone (and the base grasp model) started from, read from their own
    sidecars (`vit_weights`, `vit_sha256`): what was run, not what was asked for."""
    found = []
    for name in backbones:
        backbone = load(run_dir / "backbones" / f"{name}.json")
        if backbone:
            found.append((name, load(Path(backbone["checkpoint"]).with_suffix(".json"))))
    found.append(("base", load(run_dir / "grasp" / "base" / "model.json")))
    cells = [f"{name}: {_weights_cell(sidecar)}" for name, sidecar in found if sidecar]
    return f"- each model's ViT started from: {'; '.join(cells)}" if cells else ""


def _weights_cell(sidecar: dict) -> str:
    if not sidecar.get("vit_sha256"):
        return "random initialisation"
    return f"`{Path(sidecar.get('vit_weights') or '?').name}` (sha256 {sidecar['vit_sha256'][:12]})"


def caveat(preset: Preset) -> list[str]:
    if preset.name == "paper":
        return []
    return [
        f"**At the `{preset.name}` preset these numbers are not meaningful science**: the models, data and "
        "training are far smaller than the thesis's, so they show that the pipeline runs end to end, not how "
        "the models compare. The thesis's numbers are printed beside ours for orientation only.",
        "",
    ]


def lpips_note(data: dict | None) -> list[str]:
    if data and data.get("lpips_unavailable"):
        return [f"LPIPS: not computed ({data['lpips_unavailable']}).", ""]
    return []


def picture(run_dir: Path, png: Path, caption: str) -> list[str]:
    """A PNG of the run directory with its caption (the path relative, so the report can move with it)."""
    return [caption, "", f"![{caption}]({png.relative_to(run_dir)})", ""] if png.exists() else []


def renders(run_dir: Path, folder: Path, label: str, count: int = 2) -> list[str]:
    """The first `count` novel-view renders (rendering | depth | ground truth) of a folder."""
    lines = []
    for png in sorted(folder.glob("*.png"))[:count]:
        lines += picture(run_dir, png, f"{label}: rendering | depth | ground truth ({png.stem})")
    return lines


def wall_time(timings: dict[str, float]) -> list[str]:
    return [
        "## Wall time",
        "",
        "| stage | seconds |",
        "|---|---:|",
        *[f"| {k} | {v:.0f} |" for k, v in timings.items()],
        f"| total | {sum(timings.values()):.0f} |",
        "",
        "From `timings.json`: each stage's wall seconds over all its segments (one interrupted and resumed",
        "counts both, to within 10 s); stages done before a resume keep their time.",
        "",
    ]


def save_report(run_dir: Path, lines: list[str]) -> Path:
    from shared.base.files import atomic_write_bytes

    lines = [*lines, *wall_time(load(run_dir / "timings.json") or {})]
    path = run_dir / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def tables_text(run_dir: Path) -> str:
    """The report's results (its tables), for printing when a study ends."""
    text = (run_dir / "report.md").read_text()
    start = text.find("## Results")
    ends = [i for i in (text.find("## Pictures", start), text.find("## Wall time", start)) if i > 0]
    return text[start : min(ends) if ends else None].strip()


def language_table(result: dict, source: str) -> str:
    """Table 5.7 (thesis 5.2.3) from an `eval-grasp --language` result, the thesis's numbers beside ours."""
    from shared.studies.reference import LANGUAGE

    cols = ("success", "colour", "shape", "both")
    rows = ["| policy | source | success | colour | shape | both |", "|---|---|---:|---:|---:|---:|"]
    for who, name in (("clip", "CLIP policy"), ("random", "random")):
        cells = [f"{result[who][c]['mean']:.3f} ± {result[who][c]['std']:.3f}" for c in cols]
        if who == "random":
            cells[0] = "-"  # counted as lifted by definition
        rows.append(f"| {name} | ours | " + " | ".join(cells) + " |")
        ref = [f"{v:.3f}" if (v := LANGUAGE[who][c]) is not None else "-" for c in cols]
        rows.append(f"| {name} | thesis | " + " | ".join(ref) + " |")
    scale = result["settings"]
    return "\n".join(
        [
            "### Table 5.7: language-conditioned grasping (success: lifted; the rest: the nearest object matches)",
            "",
            *rows,
            "",
            f"Ours from: `{source}` ({scale['scenes']} scenes x {scale['repeats']} repeats, preset {scale['preset']}, "
            f"CLIP {scale['clip_model']}; thesis: 60 scenes x 6 repeats, CLIP ViT-B/32)",
        ]
    )
