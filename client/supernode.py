"""Running Flower's SuperNode for a site: relay its output, tell why it gave up, retry a refused activation."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from typing import IO

from shared.base.errors import UserError
from shared.base.private_net import entering
from shared.base.processes import stop_group, tied_to_parent
from shared.federation.transport import accepts_connections

REJOIN_PAUSE = 5.0  # seconds between tries while the server refuses to activate this site
# Before the SuperNode starts: how often and for how long to look for the server's port. Flower's
# own connection retries back off exponentially with jitter, so a site started a few seconds before
# its server waited up to 17 s more for its first connection (the tiny demo's pool-fed log:
# "Connection successful after 17.11 seconds and 6 tries"); a port that accepts means the SuperLink
# behind it is up, as the server opens its proxy only after the SuperLink (server/federated_run.py).
PORT_POLL = 0.2
PORT_WAIT = 600.0  # then the SuperNode starts anyway and Flower's retries take over
PROXY_VARIABLES = ("https_proxy", "http_proxy", "all_proxy", "grpc_proxy")
NOT_ACTIVATED = (
    "the server refused this site: its key is not registered (`server --site-key NAME.pub`), or the server "
    "still counts this site as online from before a crash"
)
# What flower-supernode prints when it gives up at the start, and what that means for the user (first match wins)
REFUSALS = (
    ("Failed to activate SuperNode", NOT_ACTIVATED),
    (
        "mismatch, certificate is not valid",
        "the server's certificate does not name the address in --superlink "
        "(re-issue it with python -m deploy.certs --san ADDRESS)",
    ),
    ("CERTIFICATE_VERIFY_FAILED", "the server's certificate is not signed by --tls-ca: use the federation's ca.crt"),
    ("WRONG_VERSION_NUMBER", "the server does not speak TLS here: it runs --insecure (or this is not its port)"),
)


def refusal(line: str) -> str | None:
    return next((meaning for marker, meaning in REFUSALS if marker in line), None)


def relay(stream: IO[bytes], sink: IO[str], seen: list[str]) -> None:
    """Copy the SuperNode's output to `sink`, keeping the first refusal it reports."""
    for raw in stream:
        line = raw.decode(errors="replace")
        sink.write(line)
        sink.flush()
        meaning = refusal(line)
        if meaning and not seen:
            seen.append(meaning)


def run_supernode(argv: list[str], env: dict[str, str], inside: int | None = None) -> tuple[int, str | None]:
    """Run flower-supernode (in the private network of process `inside`, if given) until it exits,
    stopping what it started: (exit code, the refusal it reported)."""
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=env,
        **tied_to_parent(entering(inside) if inside is not None else None),
    )
    refused: list[str] = []
    reader = threading.Thread(target=relay, args=(proc.stdout, sys.stderr, refused), daemon=True)
    reader.start()
    try:
        code = proc.wait()
        reader.join(timeout=5)
    finally:
        stop_group(proc)
    return code, (refused[0] if refused else None)


def wait_for_server(host: str, port: int, env: Mapping[str, str] = os.environ, wait: float = PORT_WAIT) -> bool:
    """Wait until the server's port accepts a connection (True), or `wait` s have passed (False),
    saying once that this site waits. Not when the SuperNode goes through a proxy (a variable of
    PROXY_VARIABLES in `env`): this process may have no direct way to the server then."""
    if any(env.get(name) or env.get(name.upper()) for name in PROXY_VARIABLES):
        return True
    deadline, said = time.monotonic() + wait, False
    while not accepts_connections(host, port, timeout=1.0):
        if time.monotonic() >= deadline:
            print(f"client: {host}:{port} still refuses; starting the SuperNode, which keeps trying", file=sys.stderr)
            return False
        if not said:
            print(f"client: waiting for the server at {host}:{port} ...", file=sys.stderr, flush=True)
            said = True
        time.sleep(PORT_POLL)
    return True


def join(argv: list[str], env: dict[str, str], superlink: str, rejoin_wait: float, inside: int | None = None) -> int:
    """Run the SuperNode; once the server refuses to activate it, try again for up to `rejoin_wait` s
    (a site restarted after a crash counts as online until two 30 s heartbeats are missed)."""
    deadline: float | None = None
    while True:
        code, refused = run_supernode(argv, env, inside)
        if refused != NOT_ACTIVATED:
            break
        if deadline is None:
            deadline = time.monotonic() + max(0.0, rejoin_wait)
        if time.monotonic() + REJOIN_PAUSE >= deadline:
            break
        print(
            f"client: the server refused to activate this site; trying again in {REJOIN_PAUSE:.0f} s "
            f"(for up to {rejoin_wait:.0f} s)",
            file=sys.stderr,
        )
        time.sleep(REJOIN_PAUSE)
    if refused:
        raise UserError(f"could not join {superlink}: {refused}")
    if code != 0:
        print(f"client: flower-supernode exited with code {code} (see its lines above)", file=sys.stderr)
    return code
