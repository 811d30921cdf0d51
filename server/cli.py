"""`server`: start Flower's SuperLink, submit the federated mVNeRF run, wait for it to finish."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from shared.cli import ArgumentParser, positive_int, run_command, vit_weights_arg
from shared.errors import UserError
from shared.files import atomic_write_text
from shared.processes import exit_on_hangup, owns_listener, stop_group, tied_to_parent
from shared.transport import (
    FLOWER_POLLING,
    ServerTLS,
    dial_host,
    load_certificate,
    names_host,
    require_secure,
    spare_loopback_port,
)

if TYPE_CHECKING:
    from server.site_keys import SiteKey

STARTED = re.compile(r"Successfully started run (\d+)")  # what `flwr run` prints
APP_DIR = Path(__file__).resolve().parents[1]  # the repository: pyproject.toml names the apps


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="server", description="Run a federation of mVNeRF sites on Flower's deployment engine.")
    p.add_argument("--federation", type=Path, help="federation file, e.g. deploy/federations/fed.toml")
    p.add_argument("--preset", help="override the file's preset (tiny, small, paper)")
    p.add_argument("--rounds", type=positive_int, help="override the file's number of rounds")
    p.add_argument(
        "--run-dir", type=Path, default=Path("runs/federation"), help="checkpoints, metrics, SuperLink state"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the SuperLink listens on (default: 127.0.0.1); anything else needs TLS or --insecure",
    )
    p.add_argument(
        "--port", type=positive_int, default=9092, help="SuperLink port for sites and control (default: 9092)"
    )
    p.add_argument(
        "--tls-ca", type=Path, metavar="CA.crt", help="the federation's CA certificate (python -m deploy.certs)"
    )
    p.add_argument(
        "--tls-cert", type=Path, metavar="SERVER.pem", help="the server certificate; its SAN names what sites dial"
    )
    p.add_argument("--tls-key", type=Path, metavar="SERVER.key", help="the server certificate's private key")
    p.add_argument(
        "--site-key",
        type=Path,
        action="append",
        default=[],
        metavar="NAME.pub",
        help="a site's public key to register (repeat; TLS turns SuperNode authentication on)",
    )
    p.add_argument("--insecure", action="store_true", help="no TLS even off loopback (warns; trusted networks only)")
    p.add_argument(
        "--eval-data",
        nargs="*",
        type=Path,
        default=[],
        help="held-out --test-views datasets for NVS every eval_every rounds",
    )
    p.add_argument(
        "--views", type=int, choices=(1, 3), default=1, help="source views of the backbone (default: 1, thesis 5.1)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the initial weights and of the sites' sampling (default: 0)"
    )
    p.add_argument(
        "--vit-weights",
        type=vit_weights_arg,
        metavar="FILE|HUB_ID",
        help="pretrained ViT for the initial weights (timm key names): a safetensors file or a hub id; "
        "default: random initialisation",
    )
    p.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its last complete round")
    return p


def wait_for_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise UserError(f"flower-superlink exited with code {proc.returncode} (see its log in the run directory)")
        with contextlib.suppress(OSError), socket.create_connection((dial_host(host), port), timeout=0.5):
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
    return {**os.environ, **FLOWER_POLLING, "FLWR_HOME": str(home), "PATH": path}


def list_runs(env: dict[str, str]) -> dict[str, str]:
    """Run id -> status of every run the SuperLink knows (its database outlives restarts)."""
    out = subprocess.run(
        [str(Path(sys.executable).with_name("flwr")), "ls", "local", "--format", "json"],
        capture_output=True,
        text=True,
        env=env,
    )
    try:
        runs = json.loads(out.stdout).get("runs", [])
    except json.JSONDecodeError:
        return {}
    return {str(r.get("run-id", r.get("run_id"))): str(r.get("status")) for r in runs}


def last_round(run_dir: Path) -> tuple[int, Path | None]:
    sidecars = sorted((run_dir / "rounds").glob("round-*.json"))
    if not sidecars:
        return 0, None
    return int(json.loads(sidecars[-1].read_text())["round"]), sidecars[-1].with_suffix(".safetensors")


def start_superlink(
    run_dir: Path, host: str, port: int, tls: ServerTLS | None, env: dict[str, str]
) -> subprocess.Popen:
    """flower-superlink with its state in RUN_DIR/superlink.db, listening (checked) on host:port."""
    security = tls.superlink_args() if tls else ["--insecure"]
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("flower-superlink")),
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
        env=env,
        start_new_session=True,
        **tied_to_parent(),
    )
    try:
        wait_for_port(host, port, 60, proc)
    except BaseException:
        stop_group(proc)
        raise
    return proc


def register_sites(run_dir: Path, tls: ServerTLS, keys: list[SiteKey]) -> None:
    """Register the sites' keys before any site can reach the SuperLink: on a first SuperLink that only
    listens on a spare loopback port; the database keeps them for the real start."""
    from server.site_keys import missing, register

    todo = missing(run_dir, keys)
    if not todo:
        return
    if not names_host(load_certificate(tls.cert, "--tls-cert"), "127.0.0.1"):
        raise UserError(
            f"--tls-cert {tls.cert} must also name 127.0.0.1 to register site keys (python -m deploy.certs adds it)"
        )
    port = spare_loopback_port()
    env = flwr_env(run_dir, "127.0.0.1", port, tls)
    link = start_superlink(run_dir, "127.0.0.1", port, tls, env)
    try:
        register(todo, env, run_dir)
    finally:
        stop_group(link)
    print(f"server: registered site keys: {', '.join(k.name for k in todo)}", file=sys.stderr)


def transport(args, run_dir: Path, clients: int) -> tuple[ServerTLS | None, list[SiteKey]]:
    """Check the TLS and key options before anything is written: (TLS files, site keys)."""
    from server.site_keys import load_site_keys, registered

    tls = ServerTLS.from_args(args.tls_ca, args.tls_cert, args.tls_key, dial_host(args.host))
    require_secure("server", args.host, tls, args.insecure, f"the SuperLink on {args.host}:{args.port}")
    if tls is None:
        if args.site_key:
            raise UserError(
                "--site-key needs TLS (--tls-ca, --tls-cert, --tls-key): site keys are checked only over TLS"
            )
        return None, []
    keys = load_site_keys(args.site_key)
    known = set(registered(run_dir)) | {k.fingerprint for k in keys}
    if len(known) < clients:
        raise UserError(
            f"TLS turns SuperNode authentication on and the federation expects {clients} sites, but "
            f"only {len(known)} have a registered key: give --site-key NAME.pub for every site"
        )
    return tls, keys


def resumed_settings(args) -> tuple[Path, dict]:
    """The run directory and settings of the run `--resume` names."""
    saved = args.resume / "federation.json"
    if not saved.is_file():
        raise UserError(f"--resume: {args.resume} holds no federated run (no federation.json)")
    return args.resume, json.loads(saved.read_text())


def new_settings(args) -> tuple[Path, dict]:
    """The run directory and settings of a new run from `--federation` and the options."""
    from shared.federation import load_federation

    if args.federation is None:
        raise UserError("give --federation FILE (or --resume DIR)")
    fed = load_federation(args.federation, preset=args.preset, rounds=args.rounds)
    if (args.run_dir / "federation.json").exists():
        raise UserError(f"{args.run_dir} already holds a federated run; use --resume {args.run_dir} or a new --run-dir")
    if args.vit_weights is not None:  # fail here, not later inside the ServerApp
        from shared.nerf.run import check_vit_weights
        from shared.presets import get_preset

        check_vit_weights(get_preset(fed.preset), args.vit_weights)
    return args.run_dir, {
        "name": fed.name,
        "preset": fed.preset,
        "rounds": fed.rounds,
        "clients": fed.clients,
        "min-clients": fed.min_clients,
        "round-timeout": float(fed.round_timeout),
        "eval-every": fed.eval_every,
        "eval-data": ",".join(str(p.resolve()) for p in args.eval_data),
        "views": args.views,
        "seed": args.seed,
        "vit-weights": str(args.vit_weights.resolve()) if args.vit_weights else "",
    }


def app_dir(run_dir: Path) -> Path:
    """What `flwr run` packs into the FAB: the project's pyproject.toml alone (it names the apps and
    their config). The apps' code is the fedgrasp installed beside each process, so the sites run
    their own ClientApp, not a copy the server sent; and packing takes milliseconds, where walking the
    checkout (its .venv included) took 3.4 s."""
    folder = run_dir / "flwr-app"
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "pyproject.toml", (APP_DIR / "pyproject.toml").read_text())
    return folder


def submit_and_wait(env: dict[str, str], run_config: dict, run_dir: Path) -> tuple[str | None, int]:
    """Submit the run to the SuperLink (`flwr run`, its log relayed) and wait for it to end: its final
    status ("finished:completed" once the ServerApp wrote finished.json; else as the SuperLink has it)."""
    (run_dir / "finished.json").unlink(missing_ok=True)
    overrides = " ".join(f"{k}={json.dumps(v)}" for k, v in run_config.items())
    flwr = Path(sys.executable).parent / "flwr"
    command = [str(flwr), "run", str(app_dir(run_dir)), "local", "--stream", "--run-config", overrides]
    run_id, code = relay_run(command, env)
    if code == 0 and (run_dir / "finished.json").is_file():
        return "finished:completed", code
    status, deadline = None, time.monotonic() + 60
    while run_id is not None and time.monotonic() < deadline:
        status = list_runs(env).get(run_id)
        if status is not None and status.startswith("finished"):
            break
        time.sleep(1)
    return status, code


def relay_run(command: list[str], env: dict[str, str]) -> tuple[str | None, int]:
    """Run `flwr run`, copying its output to ours: (the run id it started, its exit code)."""
    run_id = None
    with subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **tied_to_parent()
    ) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            found = STARTED.search(line)
            run_id = run_id or (found.group(1) if found else None)
    return run_id, proc.returncode


def serve(args) -> int:
    run_dir, settings = resumed_settings(args) if args.resume is not None else new_settings(args)
    tls, keys = transport(args, run_dir, int(settings["clients"]))  # checked before anything is written
    check_port_free(args.host, args.port)
    if args.resume is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "federation.json", json.dumps(settings, indent=2))
    offset, checkpoint = last_round(run_dir) if args.resume is not None else (0, None)
    if offset >= settings["rounds"]:
        print(f"server: {run_dir} already finished {offset} rounds", file=sys.stderr)
        return 0
    run_config = {k: v for k, v in settings.items() if k != "name"}
    run_config.update(
        {
            "run-dir": str(run_dir.resolve()),
            "round-offset": offset,
            "resume-from": str(checkpoint.resolve()) if checkpoint else "",
        }
    )
    if tls is not None:
        register_sites(run_dir, tls, keys)
    env = flwr_env(run_dir, dial_host(args.host), args.port, tls)
    superlink = start_superlink(run_dir, args.host, args.port, tls, env)
    try:
        status, code = submit_and_wait(env, run_config, run_dir)
        if status != "finished:completed":
            print(f"server: the run ended as {status!r} (flwr run exited {code})", file=sys.stderr)
            return 1
        print(f"server: {settings['rounds']} rounds completed; checkpoints in {run_dir / 'rounds'}", file=sys.stderr)
        return 0
    finally:
        stop_group(superlink)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    exit_on_hangup()  # SIGTERM, SIGHUP: the cleanup in `finally` runs (SIGKILL: the children die with us)
    return run_command("server", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
