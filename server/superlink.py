"""Flower's SuperLink as a child of `server`: its port checked free and then its own, its tools'
environment (loopback only: the sites reach it through server/proxy.py), site keys registered."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from shared.base.errors import UserError
from shared.base.private_net import entering
from shared.base.processes import owns_listener, stop_group, tied_to_parent
from shared.federation.transport import FLOWER_POLLING, ServerTLS, accepts_connections, dial_host

if TYPE_CHECKING:
    from server.site_keys import SiteKey


def wait_for_port(host: str, port: int, timeout: float, proc: subprocess.Popen, private: bool = False) -> None:
    """Until `proc` listens on host:port; in a private network (which no one else shares) its own
    socket table tells, as nothing outside can connect."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise UserError(f"flower-superlink exited with code {proc.returncode} (see its log in the run directory)")
        if private:
            if owns_listener(proc.pid, port, netns_of=proc.pid):
                return
            time.sleep(0.3)
            continue
        if accepts_connections(dial_host(host), port):
            if owns_listener(proc.pid, port) is False:  # someone else answered: not our SuperLink
                raise UserError(f"another process listens on port {port}: not the SuperLink this server started")
            return
        time.sleep(0.3)
    raise UserError(f"flower-superlink did not listen on {host}:{port} within {timeout:.0f} s")


def check_port_free(host: str, port: int) -> None:
    """Fail before anything is written when host:port is taken (a stale flower-superlink would
    otherwise receive the run)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # past connections (TIME_WAIT) do not count
        try:
            s.bind((host, port))
        except OSError as e:
            raise UserError(
                f"port {port} on {host} is in use ({e.strerror}): a SuperLink left running? stop it or choose --port"
            ) from None


def flwr_env(run_dir: Path, dial: str, port: int, tls: ServerTLS | None) -> dict[str, str]:
    """Environment for Flower's tools, with a `local` connection to the SuperLink at dial:port."""
    home = run_dir / "flwr-home"
    home.mkdir(parents=True, exist_ok=True)
    address = f"[{dial}]:{port}" if ":" in dial else f"{dial}:{port}"
    security = f'root-certificates = "{tls.ca}"\n' if tls else "insecure = true\n"
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "local"\n\n[superlink.local]\naddress = "{address}"\n{security}'
    )
    # Flower's processes start helpers (flower-superexec) by name: put this environment's scripts first
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    # FLWR_INTERNAL_GRPC_*=1 would start Flower's legacy gRPC APIs on 0.0.0.0, around the proxy
    inherited = {k: v for k, v in os.environ.items() if not k.startswith("FLWR_INTERNAL_GRPC")}
    return {**inherited, **FLOWER_POLLING, "FLWR_HOME": str(home), "PATH": path}


def list_runs(env: dict[str, str], inside: int | None = None) -> dict[str, str]:
    """Run id -> status of every run the SuperLink knows (its database outlives restarts); `inside`:
    the process whose private network the SuperLink is in (shared/base/private_net.py)."""
    out = subprocess.run(
        [str(Path(sys.executable).with_name("flwr")), "ls", "local", "--format", "json"],
        capture_output=True,
        text=True,
        env=env,
        **in_network(inside),
    )
    try:
        runs = json.loads(out.stdout).get("runs", [])
    except json.JSONDecodeError:
        return {}
    return {str(r.get("run-id", r.get("run_id"))): str(r.get("status")) for r in runs}


def in_network(inside: int | None) -> dict:
    """Popen keywords that start a child in the private network of process `inside` (None: here)."""
    return {} if inside is None else {"preexec_fn": entering(inside)}


def start_superlink(
    run_dir: Path,
    host: str,
    port: int,
    tls: ServerTLS | None,
    env: dict[str, str],
    inside: int | None = None,
    reply_cap: tuple[int, int] | None = None,
) -> subprocess.Popen:
    """flower-superlink with its state in RUN_DIR/superlink.db, listening (checked) on host:port, in
    the private network of process `inside` when one is given; a site's reply of more than
    `reply_cap` (objects, bytes) is refused before it is stored (server/pinned_superlink.py; None:
    Flower's own handlers, for the tests that drive a SuperLink without a model)."""
    from server.pinned_superlink import BYTES_ENV, OBJECTS_ENV, launcher

    security = tls.superlink_args() if tls else ["--insecure"]
    proc = subprocess.Popen(
        [
            *launcher(run_dir / "superlink-bin"),
            *security,
            "--database",
            str(run_dir / "superlink.db"),
            "--disable-runtime-dependency-installation",
            "--host",
            host,
            "--port",
            str(port),
        ],
        stdout=open(run_dir / "superlink.log", "ab"),
        stderr=subprocess.STDOUT,
        env={**env, **({OBJECTS_ENV: str(reply_cap[0]), BYTES_ENV: str(reply_cap[1])} if reply_cap else {})},
        start_new_session=True,
        **tied_to_parent(entering(inside) if inside is not None else None),
    )
    try:
        wait_for_port(host, port, 60, proc, private=inside is not None)
    except BaseException:
        stop_group(proc)
        raise
    return proc


def register_sites(run_dir: Path, keys: list[SiteKey], env: dict[str, str], inside: int | None = None) -> None:
    """Register the sites' keys on the running (loopback) SuperLink, before the proxy lets any site in."""
    from server.site_keys import missing, register

    todo = missing(run_dir, keys)
    if todo:
        register(todo, env, run_dir, in_network(inside))
        print(f"server: registered site keys: {', '.join(k.name for k in todo)}", file=sys.stderr)
