"""A federated run served: the SuperLink on loopback (in a private network where the system allows
one), the sites' keys registered, nginx on the sites' port passing the Fleet API only, the run
submitted with `flwr run` and waited for. `server` (server/cli.py) checks its options, writes the
run directory's `federation.json`, and calls `serve_federation`."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from server.private_link import open_private_link
from server.proxy import MAX_BODY, check_proxy, secure_body_limit, start_proxy
from server.superlink import flwr_env, list_runs, register_sites, start_superlink
from shared.base.files import atomic_write_text
from shared.base.private_net import entering
from shared.base.processes import stop_group, tied_to_parent
from shared.federation.settings import RunSettings, config_args
from shared.federation.transport import ServerTLS, dial_host, spare_loopback_port

if TYPE_CHECKING:
    from server.site_keys import SiteKey

STARTED = re.compile(r"Successfully started run (\d+)")  # what `flwr run` prints
APP_DIR = Path(__file__).resolve().parents[1]  # the repository: pyproject.toml names the apps
LOOPBACK = "127.0.0.1"  # where the SuperLink listens, for the proxy and the server's own tools


@dataclass(frozen=True)
class Listening:
    """Where and how the sites reach this server."""

    host: str
    port: int
    tls: ServerTLS | None = None
    keys: list[SiteKey] = field(default_factory=list)  # the sites' public keys to register (TLS only)
    isolate: str = "auto"  # the SuperLink in a private network: auto, yes, no (server/private_link.py)


def serve_federation(run_dir: Path, settings: RunSettings, listening: Listening) -> int:
    """Serve the submitted run until it ends: 0 once every round completed, else 1 (with the reason on stderr)."""
    host, port, tls, keys = listening.host, listening.port, listening.tls, listening.keys
    # the SuperLink on a loopback port (of a private network where the system allows one); the
    # sites' port is the proxy's, opened once the keys are in
    link_port = spare_loopback_port()
    env = flwr_env(run_dir, LOOPBACK, link_port, tls)
    limits = reply_limits(settings)
    private = open_private_link(run_dir, link_port, listening.isolate)
    inside = private.pid if private else None
    children: list[subprocess.Popen] = []
    try:
        children.append(
            start_superlink(run_dir, LOOPBACK, link_port, tls, env, inside, (limits.objects, limits.nbytes))
        )
        if tls is not None:
            register_sites(run_dir, keys, env, inside)
        upstream = private.socket if private else link_port
        children.append(start_proxy(run_dir, host, port, upstream, tls, limits.body))
        check_proxy(dial_host(host), port, tls)
        status, code = submit_and_wait(env, settings, run_dir, inside)
        if status != "finished:completed":
            print(f"server: the run ended as {status!r} (flwr run exited {code})", file=sys.stderr)
            return 1
        finished = json.loads((run_dir / "finished.json").read_text())
        if "stopped" in finished:  # the privacy budget (server/privacy.py): a clean end before the last round
            print(
                f"server: stopped after round {finished['rounds']} of {settings.rounds}: {finished['stopped']}; "
                f"checkpoints in {run_dir / 'rounds'}",
                file=sys.stderr,
            )
            return 0
        print(f"server: {settings.rounds} rounds completed; checkpoints in {run_dir / 'rounds'}", file=sys.stderr)
        return 0
    finally:
        for child in reversed(children):
            stop_group(child)
        if private:
            private.close()


def app_dir(run_dir: Path) -> Path:
    """What `flwr run` packs into the FAB: the project's pyproject.toml alone (it names the apps and
    their config). The apps' code is the fedgrasp installed beside each process, so the sites run
    their own ClientApp, not a copy the server sent; and packing takes milliseconds, where walking the
    checkout (its .venv included) took 3.4 s."""
    folder = run_dir / "flwr-app"
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "pyproject.toml", (APP_DIR / "pyproject.toml").read_text())
    return folder


def submit_and_wait(
    env: dict[str, str], settings: RunSettings, run_dir: Path, inside: int | None = None
) -> tuple[str | None, int]:
    """Submit the run to the SuperLink (`flwr run`, its log relayed; in the private network of process
    `inside`) and wait for it to end: its final status ("finished:completed" once the ServerApp wrote
    finished.json; else as the SuperLink has it)."""
    (run_dir / "finished.json").unlink(missing_ok=True)
    overrides = config_args(settings.to_config())
    flwr = Path(sys.executable).parent / "flwr"
    command = [str(flwr), "run", str(app_dir(run_dir)), "local", "--stream", "--run-config", overrides]
    run_id, code = relay_run(command, env, inside)
    if code == 0 and (run_dir / "finished.json").is_file():
        return "finished:completed", code
    status, deadline = None, time.monotonic() + 60
    while run_id is not None and time.monotonic() < deadline:
        status = list_runs(env, inside).get(run_id)
        if status is not None and status.startswith("finished"):
            break
        time.sleep(1)
    return status, code


def relay_run(command: list[str], env: dict[str, str], inside: int | None = None) -> tuple[str | None, int]:
    """Run `flwr run`, copying its output to ours: (the run id it started, its exit code). Whatever
    ends the relay (SIGTERM's SystemExit included) stops the child first: `Popen.__exit__` would wait
    for a child that only ends with the run."""
    run_id = None
    proc = subprocess.Popen(
        command,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        **tied_to_parent(entering(inside) if inside is not None else None),
    )
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            found = STARTED.search(line)
            run_id = run_id or (found.group(1) if found else None)
        proc.wait()
    finally:
        stop_group(proc, grace=5.0)
        if proc.stdout is not None:
            proc.stdout.close()
    return run_id, proc.returncode


@dataclass(frozen=True)
class ReplyLimits:
    """How large one site's reply may be: its objects and their bytes (the SuperLink stores no more,
    server/pinned_superlink.py), and one request's body (the proxy's cap)."""

    objects: int
    nbytes: int
    body: str


def reply_limits(settings: RunSettings) -> ReplyLimits:
    """The limits for the model of `settings`' preset, from its parameters' shapes (built on torch's
    meta device: no memory, no initialisation). The packed reply is one array per dtype
    (shared/federation/packing.py); under SecAgg+ the masked update is one record of 64-bit integers per
    floating-point parameter (flwr 1.42 secaggplus_mod), never chunked, so one push carries it whole."""
    import torch

    from server.grid import bytes_for_sizes, objects_for_sizes
    from shared.config.presets import get_preset
    from shared.nerf.model import MVNeRF

    with torch.device("meta"):
        state = MVNeRF(get_preset(settings.preset).nerf).state_dict()
    packed: dict[torch.dtype, int] = {}
    for t in state.values():
        packed[t.dtype] = packed.get(t.dtype, 0) + t.numel() * t.element_size()
    sizes = list(packed.values())
    if not settings.secure_aggregation:
        return ReplyLimits(objects_for_sizes(sizes), bytes_for_sizes(sizes), MAX_BODY)
    floats = sum(t.numel() for t in state.values() if t.is_floating_point())
    secure = [*sizes, 8 * floats]
    return ReplyLimits(objects_for_sizes(secure), bytes_for_sizes(secure), secure_body_limit(floats))
