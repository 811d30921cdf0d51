"""The results committed under docs/results/ are what their JSON files say (README and report)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from report_check import cell_values, check_intervals, check_report

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "docs" / "results" / "small"


def test_readme_results_match_their_json():
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Results") :]
    section = section[: section.index("\n## ", 4)]
    assert check_report(SMALL, section) >= 5  # at least the pool row of table 5.4


def test_the_sized_comparisons_report_matches_its_json():
    """docs/results/small/comparison, the run kept in the repository: every table cell and interval of
    its report from the JSON and the per-object outcomes it names (the report is written at its end)."""
    run = SMALL / "comparison"
    report = run / "report.md"
    if not report.exists():  # still running: nothing to check yet
        assert (run / "compare.json").exists()
        return
    text = report.read_text()
    assert check_report(run, text) == 90  # tables 5.1, 5.2, 5.4, 5.5 (LPIPS: no weights here)
    assert check_intervals(run, text) == 2 * (6 * 4 + 6 * 5)  # six models in four scenarios, six pairs in five rows


def _rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in text.splitlines() if ln.startswith("| ")]


def test_readmes_decisions_and_intervals_are_the_sized_reports():
    """README's paired table (strict success, every scenario pooled) and its rates with intervals are
    rows of the comparison's report, cell for cell (whose cells `check_intervals` checks against the
    per-object outcomes)."""
    readme = (REPO / "README.md").read_text()
    report = (SMALL / "comparison" / "report.md").read_text()
    strict = report.split("#### strict success: each model")[1].split("#### lifted")[0]
    pairs = {(r[0], r[1]): r for r in _rows(strict.split("#### strict success: pairs")[1])}
    models = {r[0]: r for r in _rows(strict.split("#### strict success: pairs")[0])}
    decided = readme.split("**What it decides**")[1].split("\n\n", 2)[1]
    checked = 0
    for row in _rows(decided)[1:]:  # A - B | A | B | difference | A only / B only | Holm p | decision
        theirs = pairs[(row[0], "all")]
        assert row[1:] == [theirs[4], theirs[5], theirs[6], theirs[7], theirs[9], theirs[10]], row
        checked += 1
    rates = readme.split("Each rate per scenario with its 95 % interval")[1].split("\n###")[0]
    for row in _rows(rates)[1:]:
        assert row == models[row[0]], row
        checked += 1
    assert checked == 6 + 6


def test_small_report_matches_its_json():
    report = SMALL / "report.md"
    if not report.exists():  # the run is still going (README "Results"); its tables are checked once it lands
        assert (SMALL / "grasp" / "pool-eval.json").exists()
        return
    text = report.read_text()
    assert check_report(SMALL, text) >= 90
    if "### Intervals and paired comparisons" in text:  # reports made since outcomes are kept
        assert check_intervals(SMALL, text) >= 2 * 6 * 4
    convergence = SMALL / "convergence" / "report.md"
    if convergence.exists():
        data = json.loads((SMALL / "convergence" / "convergence.json").read_text())
        for name, points in data["points"].items():
            for p in points:
                assert f"| {name} | {p['round']} | {p['site_steps']:.0f} | {p['psnr']:.2f} |" in convergence.read_text()


def _tracked_bytes(folder: Path) -> int:
    import subprocess

    files = subprocess.run(["git", "-C", str(REPO), "ls-files", "--", str(folder)], capture_output=True, text=True)
    return sum((REPO / f).stat().st_size for f in files.stdout.split() if (REPO / f).is_file())


def test_results_folder_stays_small():
    """What git keeps of the results: the finished results under 5 MB; each run kept in the
    repository (a long run's directory: `location.json`, shared/studies/repository_run.py; models, the
    checkpoints a resume needs, journals) under 100 MB in its current tree (its history's growth is the
    closing notes' `git count-objects`)."""
    runs = [d for d in SMALL.iterdir() if (d / "location.json").is_file()]
    assert SMALL / "comparison" in runs
    assert _tracked_bytes(SMALL) - sum(_tracked_bytes(run) for run in runs) < 5 * 2**20
    for run in runs:
        assert _tracked_bytes(run) < 100 * 2**20, run


def test_language_table_matches_its_json():
    """Table 5.7 at small (`docs/results/small/language/`): every "ours" cell is the JSON's mean ± std."""
    folder = SMALL / "language"
    data = json.loads((folder / "language.json").read_text())
    checked = 0
    for text in ((folder / "language.md").read_text(), (REPO / "README.md").read_text()):
        rows = re.findall(r"^\| (CLIP policy|random) \| ours \| (.+) \|$", text, flags=re.M)
        assert len(rows) == 2, rows
        for who, cells in rows:
            entry = data["clip" if who == "CLIP policy" else "random"]
            for cell, metric in zip(cells.split(" | "), ("success", "colour", "shape", "both"), strict=True):
                if cell.strip() == "-":
                    assert who == "random" and metric == "success"
                    continue
                got = cell_values(cell.strip())
                assert got is not None and got[1] is not None, (who, metric, cell)
                mean, std = got
                assert abs(mean - entry[metric]["mean"]) <= 0.0005 + 1e-9, (who, metric, cell)
                assert abs(std - entry[metric]["std"]) <= 0.0005 + 1e-9, (who, metric, cell)
                checked += 1
    assert checked == 14
