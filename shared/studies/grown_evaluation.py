"""A finished grasp evaluation grown with new test scenes, playing only those.

A comparison sized by a guess of the models' disagreement may turn out too small: its report's
sizing says how many paired objects a difference needs (`paired_report`). More scenes then come
from the same test stream: scene i of a scenario is drawn from (seed, scenario, i) alone
(`shared.evaluation.episode.scene_rng`), and an episode's planner from (seed, repeat), so the
first N scenes of a larger evaluation are the N scenes already played, episode for episode. A
grown evaluation keeps those and plays scenes N.. only.

- `grown_preset`: the preset with the evaluation's scene counts a study asks for (`--grasp-scenes`,
  `--other-grasp-scenes`). The counts a run has grown to are kept in its marker and hold on every
  later resume; an evaluation never shrinks (fewer scenes than it already has are refused).
- `reopen`: a finished evaluation of fewer scenes than asked is turned back into the journal its
  next run reads (`shared.evaluation.journal`, the settings it will be played with), and its
  result is removed, so the study's stage runs again and plays only the missing episodes. Killed
  anywhere, it resumes: before the result is removed, reopening again rewrites the same journal.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.config.presets import Preset
from shared.config.scenario_names import SCENARIOS

KEY = "grasp_scenes_grown"  # in a study's marker: {"grasp_scenes": N, "other_grasp_scenes": M}
FIELDS = ("grasp_scenes", "other_grasp_scenes")


def scene_counts(preset: Preset) -> dict[str, int]:
    """Test scenes per scenario of the preset's grasping evaluation."""
    return {s: preset.compare.scenes(s) for s in SCENARIOS}


def grown_preset(
    preset: Preset, marker: Path, grasp_scenes: int | None, other_grasp_scenes: int | None
) -> tuple[Preset, dict[str, int]]:
    """The preset with the scene counts asked for, or those the run (its `marker`) grew to before;
    returns it and what differs from the preset (empty: nothing grown)."""
    stored = json.loads(marker.read_text()).get(KEY, {}) if marker.is_file() else {}
    asked = {k: v for k, v in zip(FIELDS, (grasp_scenes, other_grasp_scenes), strict=True) if v is not None}
    base = preset.compare
    if base.other_grasp_scenes is None:  # the others' count stated, so growing prism-simple keeps it
        base = replace(base, other_grasp_scenes=base.grasp_scenes)
    for name, value in asked.items():
        floor = max(int(getattr(base, name)), int(stored.get(name, 0)))
        if value < floor:
            raise UserError(
                f"--{name.replace('_', '-')} {value}: this evaluation has {floor} already; it grows with new scenes, "
                "it never drops any"
            )
    counts = {**stored, **asked}
    grown = {k: v for k, v in counts.items() if v != getattr(base, k)}
    return (replace(preset, compare=replace(base, **grown)) if grown else preset), grown


def stage_suffix(grown: dict[str, int]) -> str:
    """What a grown evaluation's stage adds to its name, so its wall time is kept beside the
    first run's ("" when nothing is grown)."""
    parts = [f"{v} {'prism-simple' if k == 'grasp_scenes' else 'other'} scenes" for k, v in sorted(grown.items())]
    return f", grown to {' and '.join(parts)}" if parts else ""


def reopen(out: Path, had: dict[str, int], scenes: dict[str, int], played: dict[str, Any], journal_file: Path) -> bool:
    """Turn the finished evaluation `out` of `had` scenes back into its journal when that is fewer than
    `scenes`; `played`: the settings its next run plays with (what the journal must hold to be read).
    True when reopened."""
    from shared.evaluation.journal import EpisodeJournal
    from shared.evaluation.outcomes import load_episodes

    if had == scenes:
        return False
    fewer = [s for s in scenes if scenes[s] < had.get(s, 0)]
    if fewer:
        raise UserError(f"{out}: has more scenes of {', '.join(fewer)} than asked; an evaluation never drops scenes")
    journal = EpisodeJournal(journal_file, played)
    for outcome in load_episodes(out):
        if outcome.key not in journal:
            journal.add(outcome)
    out.unlink()
    return True
