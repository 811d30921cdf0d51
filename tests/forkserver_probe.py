"""A command for tests/test_warm_clientapp.py to start through client/forkserver.py: it prints what
process it became (its arguments, folder, umask, pid, one environment variable, whether a module
the forkserver imported is there), then sleeps or exits as its first argument says."""

from __future__ import annotations

import json
import os
import sys
import time


def report() -> None:
    umask = os.umask(0)
    os.umask(umask)
    seen = {
        "argv": sys.argv,
        "cwd": os.getcwd(),
        "umask": umask,
        "pid": os.getpid(),
        "probe": os.environ.get("PROBE"),
        "forkserver-only": os.environ.get("FORKSERVER_ONLY"),
        "preloaded": "xml.dom.minidom" in sys.modules,
    }
    print(json.dumps(seen), flush=True)
    print("to stderr", file=sys.stderr, flush=True)
    if sys.argv[1] == "sleep":
        time.sleep(600)
    sys.exit(int(sys.argv[1]))
