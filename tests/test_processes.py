"""The commands stop what they started, including helpers Flower detaches into their own sessions."""

import subprocess
import sys
import time

from shared.processes import detached_helpers, stop_group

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
