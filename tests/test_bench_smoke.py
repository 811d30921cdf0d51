"""`make bench`'s files still run: every bench once at tiny (FEDGRASP_BENCH_SMOKE=1), no timing asserted,
so a bench that no longer runs is caught in the edit loop, not the next time someone measures (the policy
bench's small row once asked 1,000 candidates of a 512 batch and failed unnoticed)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent / "bench"
# Per bench: what its smoke report must hold besides a row in every table: rows or sections that only a run
# that got through its every part writes (labels of the bench's own, not figures of a preset)
CHECKS = {
    "bench_federation.py": (
        "| tiny | 1 |",
        "where a round goes",
        "| tiny | after (warm start) |",
        "| flwr-clientapp --help |",
        "seconds per training step",
        "| SecAgg+ |",
    ),
    "bench_grasp.py": ("| tiny | 3 |", "| dgrasp | jacobian |", "| forward (no grad) |", "| what-if: 16 |"),
    "bench_nerf.py": ("(preset) |", "| tiny | fine |", "| tiny | field (whole call) |", "## Thread probe"),
    "bench_nvs.py": ("| tiny |", "## Images per second"),
    "bench_policy.py": (
        "| by hand |",
        "| 2 processes at once |",
        "| by hand, `small-dgrasp-1v-early` |",
        "| policy, tiny 3-view model |",
        "## Profile",
    ),
    "bench_proxy.py": ("| alone |", "| beside 20 slow connections"),
    "bench_render.py": ("| tiny | 80x60 | 1 x 2 |", "| egl |", "| prism-simple --preset tiny |", "ycb-simple"),
    "bench_scale.py": ("| backbone |", "| readout |", "| policy |"),
}
# A federation's processes (SuperLink, two SuperNodes, a ClientApp process per site and round, the sites' data
# and train-nerf runs) take ~70 s for one tiny round (twice: the sites as before their warm start and now) and
# ~2.5 min more for the secure-aggregation pair (2 rounds each) on a busy 2-core machine: with the slow tests
# (`make bench-smoke`), not in `make test-fast`; and not in `make test` either (FEDGRASP_BENCH_SMOKE_ALL=1
# asks for it), where its 2 minutes would take the suite past its 30 minutes on 2 cores while the federation's
# own end-to-end tests (tests/test_federation_e2e.py, tests/test_warm_clientapp.py) run the same processes
SLOW = {"bench_federation.py"}
ALL = os.environ.get("FEDGRASP_BENCH_SMOKE_ALL") == "1"
SKIPPED_HERE = pytest.mark.skipif(not ALL, reason="make bench-smoke runs it (FEDGRASP_BENCH_SMOKE_ALL=1)")
NOT_A_NUMBER = re.compile(r"\b(nan|inf)\b", re.IGNORECASE)


def tables(report: str) -> list[list[str]]:
    """Each markdown table of the report as its data rows (the lines after the header's |---| line)."""
    found, rows = [], None
    for line in report.splitlines():
        if line.startswith("|---"):
            rows = []
            found.append(rows)
        elif rows is not None and line.startswith("|"):
            rows.append(line)
        else:
            rows = None
    return found


def test_every_bench_has_a_smoke_check():
    assert sorted(p.name for p in BENCH.glob("bench_*.py")) == sorted(CHECKS)


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=[pytest.mark.slow, SKIPPED_HERE] * (n in SLOW)) for n in CHECKS]
)
def test_bench_runs_at_tiny(name, tmp_path):
    # one torch thread unless told otherwise: tiny's shapes gain little from more, and beside other work
    # the benches' probe may still pick all cores and then wait on a descheduled thread every op
    env = {
        "FEDGRASP_BENCH_THREADS": "1",
        **os.environ,
        "FEDGRASP_BENCH_SMOKE": "1",
        "FEDGRASP_BENCH_OUT": str(tmp_path),
    }
    argv = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(BENCH / name)]
    argv += ["-o", "python_files=bench_*.py"]
    out = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = (tmp_path / f"{name.removeprefix('bench_').removesuffix('.py')}.md").read_text()
    missing = [check for check in CHECKS[name] if check not in report]
    assert not missing, f"{name}: {missing} not in its report:\n{report}"
    found = tables(report)
    assert found and all(found), f"{name}: a table without rows:\n{report}"
    bad = [row for rows in found for row in rows if NOT_A_NUMBER.search(row)]
    assert not bad, f"{name}: not a number in {bad}"
