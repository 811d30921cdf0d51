"""A study stage's wall time counts every segment: interrupted, failed and resumed ones."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from shared.base.errors import UserError
from shared.studies import study
from shared.studies.study import RUNNING, Study


def test_a_finished_stage_records_its_seconds_and_leaves_nothing_running(tmp_path):
    s = Study(tmp_path)
    assert s.stage("nap", tmp_path / "nap.json", lambda: time.sleep(0.2)) is None
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert 0.2 <= timings["nap"] < 5
    assert json.loads((tmp_path / RUNNING).read_text()) == {}


def test_a_failed_stage_adds_its_seconds_to_the_rerun(tmp_path):
    def fail():
        time.sleep(0.3)
        raise UserError("no data")

    with pytest.raises(UserError, match="stage work failed: no data"):
        Study(tmp_path).stage("work", tmp_path / "work.json", fail)
    assert json.loads((tmp_path / RUNNING).read_text())["work"] >= 0.3
    assert not (tmp_path / "timings.json").exists()
    Study(tmp_path).stage("work", tmp_path / "work.json", lambda: time.sleep(0.1))
    assert json.loads((tmp_path / "timings.json").read_text())["work"] >= 0.4
    assert json.loads((tmp_path / RUNNING).read_text()) == {}


def test_the_heartbeat_saves_a_running_stage(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "HEARTBEAT_S", 0.05)
    seen: list[float] = []

    def work():
        time.sleep(0.4)
        seen.append(json.loads((tmp_path / RUNNING).read_text())["work"])

    Study(tmp_path).stage("work", tmp_path / "work.json", work)
    assert 0.2 <= seen[0] <= 0.4


KILLED = """
import sys, time
from pathlib import Path
from shared.studies import study
study.HEARTBEAT_S = 0.05
study.Study(Path(sys.argv[1])).stage("long", Path(sys.argv[1]) / "long.json", lambda: time.sleep(60))
"""


def test_a_killed_stage_counts_what_it_had_done_when_resumed(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", KILLED, str(tmp_path)])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            running = tmp_path / RUNNING
            if running.exists() and json.loads(running.read_text() or "{}").get("long", 0) >= 0.5:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the running stage never saved its seconds")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    before = json.loads((tmp_path / RUNNING).read_text())["long"]
    Study(tmp_path).stage("long", tmp_path / "long.json", lambda: time.sleep(0.1))
    total = json.loads((tmp_path / "timings.json").read_text())["long"]
    assert total >= before + 0.1
