"""The commands stop what they started, including helpers Flower detaches into their own sessions."""

import subprocess
import sys
import time

from shared.base.processes import detached_helpers, stop_group

SLEEP = [sys.executable, "-c", "import time; time.sleep(60)"]


def test_stop_group_also_stops_detached_helpers():
    parent = subprocess.Popen(SLEEP, start_new_session=True)
    helper = subprocess.Popen(SLEEP + ["--parent-pid", str(parent.pid)], start_new_session=True)
    other = subprocess.Popen(SLEEP + ["--parent-pid", "1"], start_new_session=True)
    try:
        time.sleep(0.3)
        assert detached_helpers(parent.pid) == [helper.pid]
        stop_group(parent, grace=5)
        helper.wait(timeout=5)
        assert parent.poll() is not None and helper.poll() is not None
        assert other.poll() is None  # someone else's helper is left alone
    finally:
        for p in (parent, helper, other):
            p.kill()


STUBBORN = [sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"]


def test_a_helpers_own_helper_is_stopped_too_and_forced_when_it_ignores_sigterm():
    # Flower's SuperExec (`--parent-pid` the SuperLink) starts `flwr-serverapp --parent-pid` the SuperExec
    parent = subprocess.Popen(SLEEP, start_new_session=True)
    helper = subprocess.Popen(SLEEP + ["--parent-pid", str(parent.pid)], start_new_session=True)
    time.sleep(0.3)
    inner = subprocess.Popen(STUBBORN + ["--parent-pid", str(helper.pid)], start_new_session=True)
    try:
        time.sleep(0.5)
        assert sorted(detached_helpers(parent.pid)) == sorted([helper.pid, inner.pid])
        started = time.monotonic()
        stop_group(parent, grace=5, helpers_grace=1.0)
        assert inner.wait(timeout=1) == -9 and time.monotonic() - started < 3
        assert helper.wait(timeout=1) == -15
    finally:
        for p in (parent, helper, inner):
            p.kill()
