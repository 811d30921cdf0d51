"""A site's own training data: rendered on first use, cached on disk, never sent anywhere."""

from __future__ import annotations

from pathlib import Path

from shared.errors import UserError
from shared.presets import Preset

POOLED = ("prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter")


def site_scenarios(scenario: str) -> tuple[str, ...]:
    """`pooled` holds all four scenarios; any other name is one scenario."""
    return POOLED if scenario == "pooled" else (scenario,)


def site_datasets(scenario: str, preset: Preset, seed: int, data_dir: Path, ycb_root: str | None = None) -> list[Path]:
    """The site's datasets, rendered if missing; file names key them by scenario, preset, seed and counts."""
    from scenarios.cli import main as scenarios

    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    r = preset.render
    paths = []
    for name in site_scenarios(scenario):
        path = data_dir / f"{name}-{preset.name}-seed{seed}-n{r.train_scenes}-v{r.views_per_scene}.mcap"
        if not path.exists():
            cmd = ["render", "--scenario", name, "--preset", preset.name, "--seed", str(seed), "--no-demos",
                   "--out", str(path)] + (["--ycb-root", ycb_root] if ycb_root else [])
            if scenarios(cmd) != 0:
                raise UserError(f"rendering the {name} data of this site failed")
        paths.append(path)
    return paths
