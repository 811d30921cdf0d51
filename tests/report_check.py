"""Every "ours" number of a study's report.md against the JSON file its table names.

A table lists its rows' sources in order under it ("Ours from: `a.json`, `b.json`"); the k-th
"ours" row must equal the k-th file: per scenario and the mean, the metric's value (novel views)
or its mean and, when printed, its std over repeats (grasping)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from shared.config.scenario_names import SCENARIOS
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


def check_intervals(run_dir: Path, report: str) -> int:
    """Each model's per-scenario rate in "Intervals and paired comparisons" against its evaluation
    JSON (objects pooled over repeats equals the mean over repeats: every repeat plays the same
    objects), its interval around it; each pair row's A and B rates against the models' rows.
    Returns the cells checked."""
    checked = 0
    for block in report.split("### Intervals and paired comparisons")[1:]:
        block = block.split("\n## ")[0].split("\n### ")[0]
        sources = re.findall(r"`([^`]+)\.episodes\.jsonl\.gz`", block.split("Outcomes from:")[1].splitlines()[0])
        for metric_block in block.split("#### ")[1:]:
            head, _, body = metric_block.partition("\n")
            metric = "strict_success" if head.startswith("strict success") else "lifted_with_recovery"
            rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in body.splitlines()]
            rows = [r for r in rows if len(r) >= 2 and not set(r[1]) <= set("-:") and r[0] not in ("model", "A - B")]
            if head.endswith("each model"):
                header = re.search(r"\| model \| (.+) \|", body).group(1).split(" | ")
                rates = {}
                for row, source in zip(rows, sources, strict=True):
                    data = json.loads((run_dir / f"{source}.json").read_text())
                    for scope, cell in zip(header, row[1:], strict=True):
                        rate = float(cell.split()[0])
                        if "[n/a]" not in cell:
                            low, high = map(float, re.search(r"\[([\d.]+), ([\d.]+)\]", cell).groups())
                            assert low <= rate <= high, (source, scope, cell)
                        rates[(row[0], scope)] = rate
                        if scope in data["scenarios"]:
                            assert abs(rate - data["scenarios"][scope][metric]["mean"]) <= 0.005 + 1e-9, (source, cell)
                            checked += 1
            else:
                for row in rows:
                    a, b = row[0].split(" - ")
                    scope = row[1]
                    assert (
                        abs(float(row[4]) - rates[(a, scope)]) <= 0.01
                        and abs(float(row[5]) - rates[(b, scope)]) <= 0.01
                    )
                    if "[n/a]" not in row[6]:
                        low, high = map(float, re.search(r"\[([-+\d.]+), ([-+\d.]+)\]", row[6]).groups())
                        assert low <= float(row[6].split()[0]) <= high, row
                    checked += 1
    return checked
