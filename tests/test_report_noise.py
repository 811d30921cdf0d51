"""A grasp table's noise note: what its ± is, and that noise is judged by the intervals, not the ±."""

from __future__ import annotations

import json
from pathlib import Path

from report_check import check_report

from shared.config.scenario_names import SCENARIOS
from shared.studies import report


def _eval_json(path: Path, objects: dict[str, int], rate: float) -> None:
    cell = lambda n: {"strict_success": {"mean": rate, "std": 0.01}, "objects": n}  # noqa: E731
    data = {"scenarios": {s: cell(n) for s, n in objects.items()}, "mean": cell(sum(objects.values()))}
    data["settings"] = {"repeats": 2}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def test_note_says_the_spread_is_the_policys_and_points_at_the_intervals(tmp_path):
    _eval_json(tmp_path / "grasp" / "pool-eval.json", dict(zip(SCENARIOS, (102, 16, 24, 6), strict=True)), 0.5)
    lines = report.table(
        tmp_path, "Table 5.4: x", [("pool", Path("grasp/pool-eval.json"), None)], "strict_success", spread=True
    )
    note = next(line for line in lines if line.startswith("The ± is"))
    assert "policy's sampling only" in note and "intervals and paired comparisons below" in note
    assert "twice" not in note and "binomial" not in note  # one rule for noise: the intervals
    assert check_report(tmp_path, "\n".join(lines)) == len(SCENARIOS) + 1  # the note leaves the table readable


def test_no_note_without_spread_or_a_file(tmp_path):
    _eval_json(tmp_path / "grasp" / "pool-eval.json", dict.fromkeys(SCENARIOS, 10), 0.5)
    rows = [("pool", Path("grasp/pool-eval.json"), None)]
    assert not any("The ± is" in line for line in report.table(tmp_path, "Table 5.4: x", rows, "strict_success"))
    rows = [("pool", Path("grasp/missing-eval.json"), None)]
    lines = report.table(tmp_path, "Table 5.4: x", rows, "strict_success", spread=True)
    assert not any("The ± is" in line for line in lines)
