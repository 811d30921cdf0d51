"""Every "ours" number of a study's report.md against the JSON file its table names.

A table lists its rows' sources in order under it ("Ours from: `a.json`, `b.json`"); the k-th
"ours" row must equal the k-th file: per scenario and the mean, the metric's value (novel views)
or its mean and, when printed, its std over repeats (grasping)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from shared.scenario_names import SCENARIOS
from shared.studies.reference import TABLES

NVS = {"psnr": 2, "ssim": 3, "lpips": 3}


def cell_values(cell: str) -> tuple[float, float | None] | None:
    if cell == "n/a":
        return None
    parts = [p.strip() for p in cell.split("±")]
    return float(parts[0]), float(parts[1]) if len(parts) > 1 else None


def check_report(run_dir: Path, report: str) -> int:
    """Asserts every table's "ours" cells; returns how many cells were checked."""
    checked = 0
    titles = {f"Table {number}": metric for number, metric, _ in TABLES}
    for section in report.split("### ")[1:]:
        title = section.split(":")[0].strip()
        if title not in titles:
            continue
        metric = titles[title]
        sources = re.findall(r"`([^`]+\.json)`", section.split("Ours from:")[1].splitlines()[0])
        rows = [ln for ln in section.splitlines() if re.match(r"\| [^|]+ \| ours \|", ln)]
        assert len(rows) == len(sources), (title, rows, sources)
        for row, source in zip(rows, sources, strict=True):
            data = json.loads((run_dir / source).read_text())
            cells = [c.strip() for c in row.strip().strip("|").split("|")[2:]]
            entries = [data["scenarios"].get(s) for s in SCENARIOS] + [data["mean"]]
            for cell, entry in zip(cells, entries, strict=True):
                got = cell_values(cell)
                if got is None:
                    assert entry is None or (metric in NVS and entry.get(metric) is None), (title, source, cell)
                    continue
                mean, std = got
                if metric in NVS:
                    assert abs(mean - entry[metric]) <= 0.5 * 10 ** -NVS[metric] + 1e-9, (title, source, cell)
                else:
                    assert abs(mean - entry[metric]["mean"]) <= 0.005 + 1e-9, (title, source, cell)
                    if std is not None:
                        assert abs(std - entry[metric]["std"]) <= 0.005 + 1e-9, (title, source, cell)
                checked += 1
    return checked
