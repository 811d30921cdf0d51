"""`server`: start Flower's SuperLink (loopback only) and the proxy the sites dial (server/proxy.py),
submit the federated mVNeRF run, wait for it to finish."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

from server.federated_run import LOOPBACK, Listening, serve_federation
from server.private_link import ISOLATE_CHOICES, require_private_network
from server.superlink import check_port_free
from shared.base.cli import ArgumentParser, port_number, positive_int, run_command, vit_weights_arg
from shared.base.errors import UserError
from shared.base.files import atomic_write_text
from shared.base.processes import exit_on_hangup
from shared.federation.privacy import DP_MODES
from shared.federation.settings import RunSettings
from shared.federation.transport import ServerTLS, require_secure

if TYPE_CHECKING:
    from server.site_keys import SiteKey

PRIVACY_FLAGS = ("dp", "dp_noise_multiplier", "dp_clip_norm", "dp_delta", "dp_target_epsilon")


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
        "(auto, yes: refuse to start where the system cannot make one; no: the host's loopback, "
        "e.g. in a container; default: auto)",
    )
    p.add_argument("--tls-ca", type=Path, metavar="CA.crt", help="the federation's CA (python -m deploy.certs)")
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
    add_update_options(p)
    return p


def add_update_options(p: ArgumentParser) -> None:
    """What a site's update may reveal and how it is sent: overrides of the federation file's keys."""
    p.add_argument(
        "--codec",
        metavar="SPEC",
        help="override the file's update codec: none, dense, lowrank:R, topk:F, each +fp16 or +int8 (default: none)",
    )
    dp = p.add_argument_group("differential privacy (override the federation file's dp* keys)")
    dp.add_argument(
        "--dp", choices=DP_MODES, help="off; central: sites clip, the server adds noise; local: sites clip and noise"
    )
    dp.add_argument("--dp-noise-multiplier", type=float, metavar="Z", help="noise std over the clip norm")
    dp.add_argument("--dp-clip-norm", type=float, metavar="C", help="the largest L2 norm of a site's update")
    dp.add_argument("--dp-delta", type=float, metavar="DELTA", help="the δ that ε is reported at (default: 1e-5)")
    dp.add_argument(
        "--dp-target-epsilon",
        type=float,
        metavar="EPS",
        help="stop the run before a round that would take ε past this (default: no limit)",
    )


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


def resumed_settings(args) -> tuple[Path, RunSettings]:
    """The run directory and settings of the run `--resume` names (its own: what it was started with)."""
    given = [k for k in ("codec", *PRIVACY_FLAGS) if getattr(args, k) is not None]
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise UserError(f"{flags}: a resumed run keeps the settings it started with (its federation.json)")
    saved = args.resume / "federation.json"
    if not saved.is_file():
        raise UserError(f"--resume: {args.resume} holds no federated run (no federation.json)")
    return args.resume, RunSettings.from_json(saved.read_text())


def new_settings(args) -> tuple[Path, RunSettings]:
    """The run directory and settings of a new run from `--federation` and the options."""
    from shared.federation.file import load_federation

    if args.federation is None:
        raise UserError("give --federation FILE (or --resume DIR)")
    privacy = {k: getattr(args, k) for k in PRIVACY_FLAGS}
    fed = load_federation(args.federation, preset=args.preset, rounds=args.rounds, codec=args.codec, **privacy)
    if (args.run_dir / "federation.json").exists():
        raise UserError(f"{args.run_dir} already holds a federated run; use --resume {args.run_dir} or a new --run-dir")
    if args.vit_weights is not None:  # fail here, not later inside the ServerApp
        from shared.config.presets import get_preset
        from shared.nerf.build import check_vit_weights

        check_vit_weights(get_preset(fed.preset), args.vit_weights)
    return args.run_dir, RunSettings.of(
        fed,
        eval_data=tuple(str(p.resolve()) for p in args.eval_data),
        views=args.views,
        seed=args.seed,
        vit_weights=str(args.vit_weights.resolve()) if args.vit_weights else "",
    )


def serve(args) -> int:
    run_dir, settings = resumed_settings(args) if args.resume is not None else new_settings(args)
    tls, keys = transport(args, run_dir, settings.clients)  # checked before anything is written
    check_port_free(args.host, args.port)
    require_private_network(args.isolate)
    if args.resume is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "federation.json", settings.to_json())
    offset, checkpoint = resumed_at(run_dir) if args.resume is not None else (0, None)
    if offset >= settings.rounds:
        print(f"server: {run_dir} already finished {offset} rounds", file=sys.stderr)
        return 0
    submitted = settings.submission(str(run_dir.resolve()), offset, str(checkpoint.resolve()) if checkpoint else "")
    return serve_federation(run_dir, submitted, Listening(args.host, args.port, tls, keys, args.isolate))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    exit_on_hangup()  # SIGTERM, SIGHUP: the cleanup in `finally` runs (SIGKILL: the children die with us)
    return run_command("server", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
