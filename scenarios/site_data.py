"""A site's own training data: rendered on first use, cached on disk, never sent anywhere."""

from __future__ import annotations

from pathlib import Path

from scenarios.dataset import RenderJob, render_dataset
from shared.config.presets import Preset
from shared.config.scenario_names import site_scenarios


def site_datasets(site: str, preset: Preset, seed: int, data_dir: Path, ycb_root: str | None = None) -> list[Path]:
    """The datasets of a site holding `site` (a scenario or `pooled`), rendered if missing; file
    names key them by scenario, preset, seed and counts."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    r = preset.render
    paths = []
    for name in site_scenarios(site):
        path = data_dir / f"{name}-{preset.name}-seed{seed}-n{r.train_scenes}-v{r.views_per_scene}.mcap"
        if not path.exists():
            render_dataset(RenderJob(name, path, preset, seed=seed, demos=False, ycb_root=ycb_root))
        paths.append(path)
    return paths
