"""`make bench`'s files still run: each bench with a smoke mode once at tiny (FEDGRASP_BENCH_SMOKE=1),
no timing asserted, so a bench that no longer runs is caught in the edit loop, not the next time
someone measures (the policy bench's small row once asked 1,000 candidates of a 512 batch and failed
unnoticed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent / "bench"
# the benches with a smoke mode (benchkit.SMOKE). The policy bench's runs here (~30 s on 2 idle cores);
# the grasp and NeRF benches' take a minute or two each at tiny, more than the suite's time budget has
# left, so they run with `make bench-smoke` (FEDGRASP_BENCH_SMOKE_ALL=1), not in CI
SMOKED = (
    "bench_policy.py",
    *(("bench_grasp.py", "bench_nerf.py") if os.environ.get("FEDGRASP_BENCH_SMOKE_ALL") else ()),
)
CHECKS = {"bench_policy.py": "| by hand |", "bench_grasp.py": "| tiny |", "bench_nerf.py": "| tiny |"}


@pytest.mark.parametrize("name", SMOKED)
def test_bench_runs_at_tiny(name, tmp_path):
    env = {**os.environ, "FEDGRASP_BENCH_SMOKE": "1", "FEDGRASP_BENCH_OUT": str(tmp_path)}
    argv = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(BENCH / name)]
    out = subprocess.run([*argv, "-o", "python_files=bench_*.py"], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = next(tmp_path.glob("*.md")).read_text()
    assert CHECKS[name] in report and "| nan" not in report
