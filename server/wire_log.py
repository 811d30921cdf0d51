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


def round_traffic(log: Path, start: float, end: float, offset: int = 0) -> tuple[dict | None, int]:
    """(bytes the sites uploaded and downloaded in requests that ended in [start, end] (seconds since
    the epoch), in all and on the push-object and pull-object routes (the arrays); None without a
    log, the offset to read the next round's from). nginx appends each request as it ends, so a
    round reads on from where the last one's requests ended, not the whole log again."""
    if not log.is_file():
        return None, offset
    out = {"uploaded": 0, "downloaded": 0, "requests": 0, "pushed": 0, "pulled": 0}
    with open(log, "rb") as f:
        f.seek(offset)
        data = f.read()
    done = 0  # bytes of `data` whose requests ended by `end`: the next round starts after them
    for raw in data.splitlines(keepends=True):
        if not raw.endswith(b"\n"):
            break  # a line nginx is still writing
        found = LINE.search(raw.decode(errors="replace").rstrip("\n"))
        if found is not None and float(found["at"]) > end:
            break
        done += len(raw)
        if found is None or float(found["at"]) < start:
            continue
        up, down = int(found["up"]), int(found["down"])
        out["uploaded"] += up
        out["downloaded"] += down
        out["requests"] += 1
        if found["path"].endswith("/push-object"):
            out["pushed"] += up
        if found["path"].endswith("/pull-object"):
            out["pulled"] += down
    return out, offset + done
