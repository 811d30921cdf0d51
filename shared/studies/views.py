"""`fedgrasp study views`: 1-view vs 3-view mVNeRF trained on prism-simple (for the preset's
`train-nerf` steps, as thesis 3.3.1), novel views scored in the four scenarios (table 3.3).

Run directory:
    data/           sites/ (prism-simple training scenes), test-*.mcap, manifest.json
    runs/           1v/ and 3v/ (train-nerf runs)
    backbones/      1v.json, 3v.json
    nvs/            1v.json, 3v.json (per scenario and mean), *-renders/
    timings.json, report.md
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from shared.base.files import atomic_write_json
from shared.studies import report
from shared.studies.reference import VIEWS
from shared.studies.stages import Setup, evaluate_nvs, render_test_sets, train_local_backbone
from shared.studies.study import Study, open_study

TITLES = {
    "psnr": "Table 3.3 (PSNR, dB, higher is better)",
    "ssim": "Table 3.3 (SSIM, higher is better)",
    "lpips": "Table 3.3 (LPIPS, lower is better)",
}


class ViewsStudy(Study):
    label: ClassVar[str] = "study views"


def run_views_study(run_dir: Path, setup: Setup, resume: bool) -> Path:
    """Data, the two backbones and their novel-view scores, each a resumable stage; returns report.md."""
    open_study(run_dir, "study.json", {"study": "views", **setup.settings()}, resume)
    s = ViewsStudy(run_dir)
    manifest = s.stage("data", s.path("data", "manifest.json"), lambda: render_data(s, setup))
    for views in (1, 3):
        name = f"{views}v"
        backbone = s.stage(
            f"{name}: backbone",
            s.path("backbones", f"{name}.json"),
            lambda: train_local_backbone(
                setup,
                [Path(manifest["train"])],
                views,
                s.path("runs", name),
                s.path("backbones", f"{name}.json"),
                f"prism-simple {name}",
            ),
        )
        s.stage(
            f"{name}: novel views",
            s.path("nvs", f"{name}.json"),
            lambda: evaluate_nvs(
                backbone, manifest["test"], views, s.path("nvs", f"{name}.json"), s.path("nvs", f"{name}-renders")
            ),
        )
    return write_report(run_dir, setup)


def render_data(s: Study, setup: Setup) -> dict:
    """The prism-simple training scenes (seed 0, as a prism-simple site's) and the four test sets."""
    from scenarios.site_data import site_datasets

    train = site_datasets("prism-simple", setup.preset, 0, s.path("data", "sites"), setup.ycb_root)[0]
    manifest = {"train": str(train), "test": render_test_sets(setup, s.path("data"))}
    atomic_write_json(s.path("data", "manifest.json"), manifest)
    return manifest


def write_report(run_dir: Path, setup: Setup) -> Path:
    p = setup.preset
    lines = [
        "# 1-view vs 3-view mVNeRF (thesis table 3.3)",
        "",
        "Two backbones trained on the same prism-simple scenes, one conditioned on 1 source view and one on 3, "
        "scored on the held-out test views (table 3.2) of all four scenarios. A 1-view backbone renders each "
        "target view from the source view nearest to it.",
        "",
        "## Scale",
        "",
        report.data_scale(p) + "; trained on prism-simple only",
        report.backbone_scale(p, "1-view and 3-view", epochs=False),
        report.vit_line(str(setup.vit_weights) if setup.vit_weights else None),
        "",
        *report.caveat(p),
        *report.lpips_note(report.load(run_dir / "nvs" / "1v.json")),
        "## Results",
        "",
    ]
    for metric, title in TITLES.items():
        rows = [(f"{v}-view", Path("nvs") / f"{v}v.json", VIEWS[metric][v]) for v in (1, 3)]
        lines += report.table(run_dir, title, rows, metric)
    pictures = ["## Pictures", ""]
    for v in (1, 3):
        pictures += report.renders(run_dir, run_dir / "nvs" / f"{v}v-renders", f"{v}-view")
    return report.save_report(run_dir, [*lines, *pictures])
