"""What crossed the wire in a round: the bytes of the Fleet API requests the sites made through the
proxy (server/proxy.py logs each request's length, its response's length and when it ended), not a
size computed from the arrays. Everything a request carries counts: HTTP headers, Flower's
protobuf framing, the serialised arrays (with TLS, the bytes before encryption: nginx counts the
request it decrypted).
"""

from __future__ import annotations

import re
from pathlib import Path

# the end of a `wire` line: "... "$request" ... $request_length $bytes_sent $msec"
LINE = re.compile(r'"(?:GET|POST|PUT|HEAD) (?P<path>\S+) [^"]*" .* (?P<up>\d+) (?P<down>\d+) (?P<at>\d+\.\d+)$')


def round_traffic(log: Path, start: float, end: float) -> dict | None:
    """Bytes the sites uploaded and downloaded in requests that ended in [start, end] (seconds since
    the epoch), in all and on the push-object route (a reply's arrays); None without a log."""
    if not log.is_file():
        return None
    out = {"uploaded": 0, "downloaded": 0, "requests": 0, "pushed": 0, "pulled": 0}
    for line in log.read_text(errors="replace").splitlines():
        found = LINE.search(line)
        if found is None or not start <= float(found["at"]) <= end:
            continue
        up, down = int(found["up"]), int(found["down"])
        out["uploaded"] += up
        out["downloaded"] += down
        out["requests"] += 1
        if found["path"].endswith("/push-object"):
            out["pushed"] += up
        if found["path"].endswith("/pull-object"):
            out["pulled"] += down
    return out
