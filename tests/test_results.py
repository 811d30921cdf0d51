"""The results committed under docs/results/ are what their JSON files say (README and report)."""

from __future__ import annotations

from pathlib import Path

from report_check import check_report

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "docs" / "results" / "small"


def test_readme_results_match_their_json():
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Results") :]
    section = section[: section.index("\n## ", 4)]
    assert check_report(SMALL, section) >= 5  # at least the pool row of table 5.4


def test_small_report_matches_its_json():
    report = SMALL / "report.md"
    if not report.exists():  # the run is still going (README "Results"); its tables are checked once it lands
        assert (SMALL / "grasp" / "pool-eval.json").exists()
        return
    assert check_report(SMALL, report.read_text()) >= 90


def test_results_folder_stays_small():
    assert sum(p.stat().st_size for p in SMALL.rglob("*") if p.is_file()) < 5 * 2**20
