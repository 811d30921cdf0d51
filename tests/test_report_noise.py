"""A grasp table's noise note: the binomial standard error from the object attempts its JSON counts."""

from __future__ import annotations

import json
from pathlib import Path

from report_check import check_report

from shared.scenario_names import SCENARIOS
from shared.studies import report


def _eval_json(path: Path, objects: dict[str, int], rate: float) -> None:
    cell = lambda n: {"strict_success": {"mean": rate, "std": 0.01}, "objects": n}  # noqa: E731
    data = {"scenarios": {s: cell(n) for s, n in objects.items()}, "mean": cell(sum(objects.values()))}
    data["settings"] = {"repeats": 2}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def test_note_gives_the_binomial_error_of_each_scenario(tmp_path):
    counts = dict(zip(SCENARIOS, (102, 16, 24, 6), strict=True))
    _eval_json(tmp_path / "grasp" / "pool-eval.json", counts, 0.5)
    lines = report.table(
        tmp_path, "Table 5.4: x", [("pool", Path("grasp/pool-eval.json"), None)], "strict_success", spread=True
    )
    note = next(line for line in lines if "binomial" in line)
    # sqrt(0.25 / n): 0.0495, 0.125, 0.102, 0.204
    for scenario, expected in zip(SCENARIOS, ("0.05 (102)", "0.12 (16)", "0.10 (24)", "0.20 (6)"), strict=True):
        assert f"{scenario} {expected}" in note
    assert check_report(tmp_path, "\n".join(lines)) == len(SCENARIOS) + 1  # the note leaves the table readable


def test_no_note_without_counts_or_spread(tmp_path):
    _eval_json(tmp_path / "grasp" / "pool-eval.json", dict.fromkeys(SCENARIOS, 10), 0.5)
    rows = [("pool", Path("grasp/pool-eval.json"), None)]
    assert not any("binomial" in line for line in report.table(tmp_path, "Table 5.4: x", rows, "strict_success"))
    rows = [("pool", Path("grasp/missing-eval.json"), None)]
    assert not any(
        "binomial" in line for line in report.table(tmp_path, "Table 5.4: x", rows, "strict_success", spread=True)
    )
