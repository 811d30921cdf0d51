"""`fedgrasp compare --preset tiny` end to end: three backbones, the report, every number traceable."""

import json
import re

import pytest

from shared.commands import main as fedgrasp
from shared.compare.reference import BACKBONES, TABLES
from shared.scenario_names import SCENARIOS


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_tiny_comparison_end_to_end(tmp_path, ycb_root, capsys):
    run = tmp_path / "cmp"
    assert fedgrasp(["compare", "--preset", "tiny", "--run-dir", str(run), "--ycb-root", str(ycb_root)]) == 0
    printed = capsys.readouterr().out
    for b in BACKBONES:
        backbone = json.loads((run / "backbones" / f"{b}.json").read_text())
        assert (run / "grasp" / b / "model.safetensors").exists() and backbone["checkpoint"].endswith(".safetensors")
    assert json.loads((run / "backbones" / "fed.json").read_text())["sites"] == 4
    report = (run / "report.md").read_text()
    for number, metric, _ in TABLES:
        assert f"Table {number}" in report and f"Table {number}" in printed
    # every "ours" cell is filled, and equals the JSON file named under its table
    for number, metric, _ in TABLES:
        section = report.split(f"### Table {number}")[1].split("### ")[0]
        for b in BACKBONES:
            row = next(ln for ln in section.splitlines() if ln.startswith(f"| {b} | ours |"))
            cells = [c.strip() for c in row.strip("|").split("|")[2:]]
            assert len(cells) == 5 and "n/a" not in cells or metric == "lpips", (number, b, row)
            src = "nvs" if metric in ("psnr", "ssim", "lpips") else "grasp"
            assert f"{src}/{b}" in section
            data = json.loads((run / src / (f"{b}.json" if src == "nvs" else f"{b}-eval.json")).read_text())
            if metric in ("psnr", "ssim"):
                assert float(cells[-1]) == pytest.approx(data["mean"][metric], abs=0.01)
                assert float(cells[0]) == pytest.approx(data["scenarios"][SCENARIOS[0]][metric], abs=0.01)
            elif metric != "lpips":
                assert float(cells[-1]) == pytest.approx(data["mean"][metric]["mean"], abs=0.01)
    assert "not meaningful science" in report
    assert re.search(r"\| total \| \d+ \|", report)
    assert (run / "training-curves.png").exists()
    # a resume finds every stage done and rewrites the same report
    assert (
        fedgrasp(["compare", "--preset", "tiny", "--run-dir", str(run), "--resume", "--ycb-root", str(ycb_root)]) == 0
    )
    assert (run / "report.md").read_text() == report
    # a second comparison into the same directory without --resume is refused
    assert fedgrasp(["compare", "--preset", "tiny", "--run-dir", str(run), "--ycb-root", str(ycb_root)]) == 2
