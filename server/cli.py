"""`server`: start Flower's SuperLink (loopback only) and the proxy the sites dial (server/proxy.py),
submit the federated mVNeRF run, wait for it to finish."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from server.private_link import ISOLATE_CHOICES, open_private_link
from server.proxy import MAX_BODY, check_proxy, secure_body_limit, start_proxy
from server.superlink import check_port_free, flwr_env, list_runs, register_sites, start_superlink
from shared.cli import ArgumentParser, port_number, positive_int, run_command, vit_weights_arg
from shared.errors import UserError
from shared.files import atomic_write_text
from shared.private_net import entering
from shared.processes import exit_on_hangup, stop_group, tied_to_parent
from shared.transport import ServerTLS, dial_host, require_secure, spare_loopback_port

if TYPE_CHECKING:
    from server.site_keys import SiteKey

STARTED = re.compile(r"Successfully started run (\d+)")  # what `flwr run` prints
APP_DIR = Path(__file__).resolve().parents[1]  # the repository: pyproject.toml names the apps
LOOPBACK = "127.0.0.1"  # where the SuperLink listens, for the proxy and the server's own tools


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
        help="address the sites dial (the proxy in front of the SuperLink; default: 127.0.0.1); anything else needs TLS or --insecure",
    )
    p.add_argument("--port", type=port_number, default=9092, help="the sites' port: the Fleet API only (default: 9092)")
    p.add_argument(
        "--isolate",
        choices=ISOLATE_CHOICES,
        default="auto",
        help="run the SuperLink in a private network that no other user of this machine can reach "
        "(auto: where the system allows it, else warn; default: auto)",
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


def transport(args, run_dir: Path, clients: int) -> tuple[ServerTLS | None, list[SiteKey]]:
    """Check the TLS and key options before anything is written: (TLS files, site keys)."""
    from server.site_keys import load_site_keys, registered

    tls = ServerTLS.from_args(args.tls_ca, args.tls_cert, args.tls_key, LOOPBACK)  # what the proxy and tools dial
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


def resumed_at(run_dir: Path) -> tuple[int, Path | None]:
    """(rounds done, the checkpoint to go on from) of a run to resume, its folder tidied (server/resume.py)."""
    from server.resume import resume_point

    point = resume_point(run_dir)
    for problem in point.skipped:
        print(f"server: not resuming from a broken checkpoint: {problem}", file=sys.stderr)
    if point.removed or point.dropped_lines:
        print(
            f"server: removed {len(point.removed)} unfinished file(s) and {point.dropped_lines} metrics line(s) "
            f"of rounds after {point.round}",
            file=sys.stderr,
        )
    return point.round, point.checkpoint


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
        "aggregation": fed.aggregation.method,
        "weight-cap": float(fed.aggregation.weight_cap),
        "expected-examples": fed.aggregation.expected_examples,
        "screen-distance": float(fed.aggregation.screen_distance),
        "malicious-sites": fed.aggregation.malicious_sites,
        "trim-fraction": float(fed.aggregation.trim_fraction),
        "secure-aggregation": fed.aggregation.secure_aggregation,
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


def submit_and_wait(
    env: dict[str, str], run_config: dict, run_dir: Path, inside: int | None = None
) -> tuple[str | None, int]:
    """Submit the run to the SuperLink (`flwr run`, its log relayed; in the private network of process
    `inside`) and wait for it to end: its final status ("finished:completed" once the ServerApp wrote
    finished.json; else as the SuperLink has it)."""
    (run_dir / "finished.json").unlink(missing_ok=True)
    overrides = " ".join(f"{k}={json.dumps(v)}" for k, v in run_config.items())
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


def body_limit(settings: dict) -> str:
    """The proxy's body cap: a 5 MiB chunk's, or under SecAgg+ the masked update's (one record)."""
    if not settings.get("secure-aggregation"):
        return MAX_BODY
    from shared.nerf.run import build_model
    from shared.presets import get_preset

    model, _ = build_model(get_preset(str(settings["preset"])), None, 0)
    return secure_body_limit(sum(p.numel() for p in model.state_dict().values() if p.is_floating_point()))


def serve(args) -> int:
    run_dir, settings = resumed_settings(args) if args.resume is not None else new_settings(args)
    tls, keys = transport(args, run_dir, int(settings["clients"]))  # checked before anything is written
    check_port_free(args.host, args.port)
    if args.resume is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "federation.json", json.dumps(settings, indent=2))
    offset, checkpoint = resumed_at(run_dir) if args.resume is not None else (0, None)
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
    # the SuperLink on a loopback port (of a private network where the system allows one); the
    # sites' port is the proxy's, opened once the keys are in
    link_port = spare_loopback_port()
    env = flwr_env(run_dir, LOOPBACK, link_port, tls)
    private = open_private_link(run_dir, link_port, args.isolate)
    inside = private.pid if private else None
    children: list[subprocess.Popen] = []
    try:
        children.append(start_superlink(run_dir, LOOPBACK, link_port, tls, env, inside))
        if tls is not None:
            register_sites(run_dir, keys, env, inside)
        upstream = private.socket if private else link_port
        children.append(start_proxy(run_dir, args.host, args.port, upstream, tls, body_limit(settings)))
        check_proxy(dial_host(args.host), args.port, tls)
        status, code = submit_and_wait(env, run_config, run_dir, inside)
        if status != "finished:completed":
            print(f"server: the run ended as {status!r} (flwr run exited {code})", file=sys.stderr)
            return 1
        print(f"server: {settings['rounds']} rounds completed; checkpoints in {run_dir / 'rounds'}", file=sys.stderr)
        return 0
    finally:
        for child in reversed(children):
            stop_group(child)
        if private:
            private.close()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    exit_on_hangup()  # SIGTERM, SIGHUP: the cleanup in `finally` runs (SIGKILL: the children die with us)
    return run_command("server", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
