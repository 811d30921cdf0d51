"""`fedgrasp scale-check` and the paper preset's steps on CPU: one backbone, readout and policy step at
full scale, with shapes that fit, finite losses and weights that move."""

from __future__ import annotations

import json

import pytest
import torch

from shared import commands
from shared.config.presets import get_preset
from shared.studies.scale_check import check_steps


def test_tiny_scale_check_command(tmp_path, capsys):
    out = tmp_path / "check.json"
    assert (
        commands.main(["scale-check", "--preset", "tiny", "--device", "cpu", "--candidates", "16", "--out", str(out)])
        == 0
    )
    steps = json.loads(out.read_text())["steps"]
    assert [s["name"] for s in steps] == ["backbone", "readout", "policy"]
    assert all(s["changed"] and s["seconds"] > 0 and s["gflop"] > 0 for s in steps)
    table = capsys.readouterr().out
    assert table.count("| True |") == 3


@pytest.mark.skipif(
    torch.cuda.is_available(),
    reason="with CUDA present --device cuda runs instead of refusing; the refusal is what this tests",
)
def test_cuda_missing_is_one_line(capsys):
    assert commands.main(["scale-check", "--preset", "tiny", "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no CUDA device" in err[0]


@pytest.mark.slow
def test_paper_preset_steps_on_cpu():
    """The paper preset's networks (ViT-B/16 on 640x480 views, width 128) take a step of each kind,
    eager (the compiled value step is held against eager at tiny, tests/test_compilation.py: a cold
    compile at these shapes would add minutes)."""
    preset = get_preset("paper")
    figures = check_steps(preset, torch.device("cpu"), compile=False, candidates=32)
    assert [f.name for f in figures] == ["backbone", "readout", "policy"]
    for f in figures:
        assert f.ok(), f


def test_readme_scale_table_matches_its_json():
    """README's paper-preset table states what docs/results/scale/paper-cpu.json measured."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    steps = {s["name"]: s for s in json.loads((root / "docs/results/scale/paper-cpu.json").read_text())["steps"]}
    rows = {}
    for line in (root / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].split(" ")[0] in steps and cells[2].replace(".", "").isdigit():
            rows[cells[0].split(" ")[0]] = cells
    assert set(rows) == set(steps)
    for name, cells in rows.items():
        assert float(cells[2]) == round(steps[name]["seconds"], 1)
        assert float(cells[3]) == round(steps[name]["peak_gib"], 1)
        assert int(cells[4].replace(",", "")) == round(steps[name]["gflop"])
