"""A site's data: rendered once, cached by scenario, preset, seed and counts, reused after restarts."""

import pytest

from scenarios.site_data import site_datasets
from shared.config.presets import get_preset
from shared.dataset import DatasetReader


@pytest.mark.slow
def test_pooled_site_renders_four_scenarios_once(tmp_path, ycb_root):
    preset = get_preset("tiny")
    first = site_datasets("pooled", preset, 3, tmp_path, str(ycb_root))
    assert [DatasetReader(p).info["scenario"] for p in first] == [
        "prism-simple",
        "ycb-simple",
        "prism-clutter",
        "ycb-clutter",
    ]
    assert all(
        DatasetReader(p).info["seed"] == 3 and len(DatasetReader(p)) == preset.render.train_scenes for p in first
    )
    stamps = [p.stat().st_mtime_ns for p in first]
    again = site_datasets("pooled", preset, 3, tmp_path, str(ycb_root))  # a restarted client
    assert again == first and [p.stat().st_mtime_ns for p in again] == stamps
    other = site_datasets("prism-simple", preset, 4, tmp_path)
    assert other[0] not in first  # another seed is another cache entry
