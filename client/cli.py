"""`client`: one site. Starts Flower's SuperNode with the site's scenario in its node config."""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from client.forkserver import forkserver
from client.pinned_flower import CLIENTAPP_IMPORTS, MAIN, SUPERNODE, guard_folder
from client.private_node import ISOLATE_CHOICES, open_private_node
from client.supernode import join, wait_for_server
from client.worker import site_worker
from shared.base.cli import ArgumentParser, add_offline, non_negative_int, port_number, positive_int, run_command
from shared.base.errors import UserError
from shared.base.private_net import entering
from shared.base.processes import exit_on_hangup, tied_to_parent
from shared.config.scenario_names import SITE_SCENARIOS
from shared.federation.settings import NodeSettings, config_args
from shared.federation.transport import FLOWER_POLLING, ClientTLS, require_secure, split_host_port

COLD = (
    "FEDGRASP_COLD_CLIENTAPP"  # "1": flwr-clientapp cold per message and Flower's own waits (as before the warm start)
)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="client", description="Run one fedgrasp site: its data stays here, only weights travel.")
    p.add_argument("--scenario", required=True, help=f"one of: {', '.join(SITE_SCENARIOS)}")
    p.add_argument("--superlink", default="127.0.0.1:9092", help="HOST:PORT of the server's SuperLink")
    p.add_argument("--data-dir", type=Path, default=Path("site-data"), help="where the site's rendered data is cached")
    p.add_argument("--seed", type=int, default=0, help="seed of the site's scenes (default: 0)")
    p.add_argument(
        "--site-index",
        type=non_negative_int,
        metavar="N",
        help="this site's index in the federation: its training draws use a seed derived from the server's --seed "
        "and N (default: the server numbers the sites in the order of their node ids; give all sites one or none)",
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        help="torch threads for this site's training (default: this machine's cores divided by the number of "
        "sites running on it, counted as flower-supernode processes at each round)",
    )
    p.add_argument("--preset", help="render the site's data for this preset now, before joining")
    p.add_argument("--port", type=port_number, default=9094, help="local port of this SuperNode (default: 9094)")
    p.add_argument(
        "--isolate",
        choices=ISOLATE_CHOICES,
        default="auto",
        help="run the SuperNode in a private network that no other user of this machine can reach, its one "
        "way out to --superlink (auto, yes: refuse where the system cannot make one; no: the host's loopback; "
        "default: auto)",
    )
    p.add_argument(
        "--tls-ca",
        type=Path,
        metavar="CA.crt",
        help="the federation's CA certificate: the server is checked against it",
    )
    p.add_argument(
        "--site-key",
        type=Path,
        metavar="NAME.key",
        help="this site's private key (its .pub is registered with the server)",
    )
    p.add_argument(
        "--insecure", action="store_true", help="no TLS even to a non-loopback server (warns; trusted networks only)"
    )
    p.add_argument(
        "--rejoin-wait",
        type=float,
        default=90.0,
        metavar="SECONDS",
        help="after the server first refuses to activate this site, keep trying this long (default: 90; a site "
        "restarted after a crash counts as online for up to two 30 s heartbeats)",
    )
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    add_allow_lists(p)
    add_offline(p)
    return p


def add_allow_lists(p: argparse.ArgumentParser) -> None:
    """What this site's operator agrees to train: the server chooses, the site refuses the rest."""
    p.add_argument(
        "--allow-preset",
        type=preset_list,
        default=("tiny", "small"),
        metavar="NAMES",
        help="presets this site agrees to train (they set its rendering and training cost); a round asking "
        "for another is refused (default: tiny,small; paper must be allowed by name)",
    )
    p.add_argument(
        "--allow-views",
        type=views_list,
        default=("1", "3"),
        metavar="COUNTS",
        help="source-view counts this site agrees to train with (default: 1,3)",
    )


def preset_list(text: str) -> tuple[str, ...]:
    from shared.config.presets import PRESETS

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in PRESETS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown preset {', '.join(bad) or repr(text)}; valid: {', '.join(PRESETS)}")
    return names


def views_list(text: str) -> tuple[str, ...]:
    counts = tuple(n.strip() for n in text.split(",") if n.strip())
    if not counts or any(c not in ("1", "3") for c in counts):
        raise argparse.ArgumentTypeError(f"source views are 1 or 3, got {text!r}")
    return counts


def site_settings(args) -> NodeSettings:
    """The site's node config from its options, its data rendered first where --preset asks."""
    from scenarios.site_data import site_datasets
    from scenarios.ycb import resolve_ycb_root
    from shared.config.scenario_names import site_scenarios

    names = site_scenarios(args.scenario)
    ycb_root = str(resolve_ycb_root(args.ycb_root)) if any(n.startswith("ycb") for n in names) else ""
    data_dir = args.data_dir.resolve()
    if args.preset:
        from shared.config.presets import get_preset

        site_datasets(args.scenario, get_preset(args.preset), args.seed, data_dir, ycb_root or None)
    return NodeSettings(
        scenario=args.scenario,
        data_dir=str(data_dir),
        seed=args.seed,
        ycb_root=ycb_root,
        allow_preset=tuple(args.allow_preset),
        allow_views=tuple(args.allow_views),
        threads=args.threads if args.threads is not None else 0,
        site_index=args.site_index if args.site_index is not None else -1,
    )


def cold_clientapp(env: dict[str, str]) -> bool:
    """`COLD` in `env`: the site as before its warm start, for benchmarks and equivalence tests."""
    value = env.get(COLD, "")
    if value not in ("", "0", "1"):
        raise UserError(f"{COLD} is 1 (start flwr-clientapp cold), 0 or unset, not {value[:20]!r}")
    return value == "1"


def serve(args) -> int:
    host, _ = split_host_port(args.superlink)
    tls = ClientTLS.from_args(args.tls_ca, args.site_key)
    require_secure("client", host, tls, args.insecure, f"the SuperLink at {args.superlink}")
    node, cold = site_settings(args), cold_clientapp(dict(os.environ))
    guard = Path(tempfile.mkdtemp(prefix="fedgrasp-fab-guard-"))
    # our flwr-clientapp first: it checks each FAB the server sends before Flower installs it (client/pinned_flower.py)
    path = os.pathsep.join([str(guard), str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    env = {**os.environ, **FLOWER_POLLING, "PATH": path}
    security = tls.supernode_args() if tls else ["--insecure"]
    # Flower's SuperNode, its pauses shortened (client/pinned_flower.py)
    argv = [sys.executable, str(guard / SUPERNODE), *security, "--superlink", args.superlink]
    private = None
    try:
        private = open_private_node(args.superlink, args.isolate)
        if private is not None:
            env = private.environment(env, args.port)
        inside = private.inside.pid if private else None
        # the forkserver enters the SuperNode's network, where its children reach the SuperNode's Runtime API
        popen = tied_to_parent(entering(inside) if inside is not None else None)
        with contextlib.ExitStack() as stack:
            starter = None if cold else stack.enter_context(forkserver(MAIN, CLIENTAPP_IMPORTS, env, **popen))
            guard_folder(guard, starter, quick_waits=not cold)
            worker = stack.enter_context(site_worker())  # trains the rounds here, in this process (client/worker.py)
            config = config_args(replace(node, worker=worker).to_config())
            wait_for_server(*split_host_port(args.superlink))  # this process's own way out, not the SuperNode's
            return join(
                [*argv, "--node-config", config, "--port", str(args.port)],
                env,
                args.superlink,
                args.rejoin_wait,
                inside,
            )
    finally:
        if private is not None:
            private.close()
        shutil.rmtree(guard, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    exit_on_hangup()  # SIGTERM, SIGHUP: the cleanup in `finally` runs (SIGKILL: the children die with us)
    return run_command("client", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
