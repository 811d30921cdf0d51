"""How `make test` spreads the suite over the cores (tests/suite_order.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from suite_order import file_seconds, longest_files_first, worker_cores

REPO = Path(__file__).resolve().parents[1]


def test_files_go_longest_first_and_keep_their_own_order():
    ids = ["tests/a.py::x", "tests/b.py::y", "tests/a.py::z", "tests/c.py::w", "tests/d.py::v", "tests/b.py::u"]
    order = [ids[i] for i in longest_files_first(ids, {"tests/b.py": 50.0, "tests/a.py": 10.0})]
    # b (50 s) before a (10 s); c and d unknown: last, in the order they came; within a file, as collected
    assert order == [
        "tests/b.py::y",
        "tests/b.py::u",
        "tests/a.py::x",
        "tests/a.py::z",
        "tests/c.py::w",
        "tests/d.py::v",
    ]
    assert longest_files_first(ids, {}) == [0, 2, 1, 5, 3, 4]  # no durations: files grouped, first seen first


def test_workers_split_the_cores_without_overlap():
    assert [worker_cores(f"gw{i}", 2, [0, 1]) for i in range(2)] == [{0}, {1}]
    assert [worker_cores(f"gw{i}", 2, [3, 1, 7, 5]) for i in range(2)] == [{1, 5}, {3, 7}]
    assert [worker_cores(f"gw{i}", 3, [0, 1]) for i in range(3)] == [{0}, {1}, {0}]  # more workers than cores
    assert worker_cores("gw0", 1, [4]) == {4}


def test_the_durations_name_test_files_that_exist():
    seconds = file_seconds()
    assert seconds and max(seconds, key=seconds.get) == "tests/test_compare.py"
    assert all((REPO / name).is_file() for name in seconds), [n for n in seconds if not (REPO / n).is_file()]


def test_a_worker_is_pinned_to_its_core_with_threads_to_match():
    usable = sorted(os.sched_getaffinity(0))
    code = (
        "import json, os, sys; sys.path.insert(0, 'tests'); from suite_order import pin_this_worker; "
        "mine = pin_this_worker(); "
        "print(json.dumps([sorted(mine), sorted(os.sched_getaffinity(0)), int(os.environ['OMP_NUM_THREADS'])]))"
    )
    env = {**os.environ, "PYTEST_XDIST_WORKER": "gw1", "PYTEST_XDIST_WORKER_COUNT": "2"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    core = sorted(worker_cores("gw1", 2, usable))
    assert json.loads(out.stdout) == [core, core, len(core)]
