"""The bytes a round crossed the proxy with (server/wire_log.py), from lines in nginx's own `wire` format
(server/proxy.py): per round, read on from where the last round's requests ended."""

from __future__ import annotations

from server.proxy import WIRE_LOG
from server.wire_log import round_traffic


def _line(path: str, up: int, down: int, at: float) -> str:
    # the fields in WIRE_LOG's order, as nginx fills them in
    return f'127.0.0.1 - - [22/Dec/2026:12:00:00 +0000] "POST /v1/fleet/{path} HTTP/1.1" 200 {down} "-" "python-httpx/0.28 (3 4)" {up} {down + 180} {at:.3f}\n'


def test_each_round_counts_the_requests_that_ended_in_it_and_reads_on_from_there(tmp_path):
    assert "$request_length $bytes_sent $msec" in WIRE_LOG.format(address="$remote_addr")
    log = tmp_path / "access.log"
    log.write_text(
        _line("pull-object", 200, 728_000, 10.5)  # round 1: the global weights down, the update up
        + _line("push-object", 728_400, 2, 11.0)
        + _line("pull-messages", 300, 90, 11.5)  # between rounds: counted by neither
        + _line("push-object", 100_000, 2, 20.2)  # round 2
    )
    first, offset = round_traffic(log, 10.0, 11.2)
    assert first == {
        "uploaded": 728_600,
        "downloaded": 728_000 + 180 + 2 + 180,
        "requests": 2,
        "pushed": 728_400,
        "pulled": 728_180,
    }
    with open(log, "a") as f:
        f.write(_line("push-object", 50, 2, 20.9)[:40])  # a line nginx is still writing
    second, offset2 = round_traffic(log, 20.0, 21.0, offset)
    assert second["pushed"] == 100_000 and second["requests"] == 1 and offset < offset2 < log.stat().st_size
    assert round_traffic(tmp_path / "none.log", 0, 1) == (None, 0)
