"""`client`: one site. Starts Flower's SuperNode with the site's scenario in its node config."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

from server.cli import stop_group
from shared.cli import ArgumentParser, positive_int, run_command
from shared.errors import UserError


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="client", description="Run one fedgrasp site: its data stays here, only weights travel.")
    p.add_argument("--scenario", required=True, help="prism-simple, ycb-simple, prism-clutter, ycb-clutter or pooled")
    p.add_argument("--superlink", default="127.0.0.1:9092", help="HOST:PORT of the server's SuperLink")
    p.add_argument("--data-dir", type=Path, default=Path("site-data"), help="where the site's rendered data is cached")
    p.add_argument("--seed", type=int, default=0, help="seed of the site's scenes (default: 0)")
    p.add_argument("--preset", help="render the site's data for this preset now, before joining")
    p.add_argument("--port", type=positive_int, default=9094, help="local port of this SuperNode (default: 9094)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.add_argument("--record-updates", type=Path, help=argparse.SUPPRESS)  # tests: keep a copy of every reply's weights
    return p


def serve(args) -> int:
    from client.site_data import site_datasets, site_scenarios
    from scenarios.scenario import get_scenario
    from scenarios.ycb import resolve_ycb_root

    names = site_scenarios(args.scenario) if args.scenario == "pooled" else (get_scenario(args.scenario).name,)
    ycb_root = str(resolve_ycb_root(args.ycb_root)) if any(n.startswith("ycb") for n in names) else ""
    data_dir = args.data_dir.resolve()
    if args.preset:
        from shared.presets import get_preset

        site_datasets(args.scenario, get_preset(args.preset), args.seed, data_dir, ycb_root or None)
    if ":" not in args.superlink:
        raise UserError(f"--superlink must be HOST:PORT, got {args.superlink!r}")
    node_config = f"scenario='{args.scenario}' data-dir='{data_dir}' seed={args.seed} ycb-root='{ycb_root}'"
    if args.record_updates:
        node_config += f" record-updates='{args.record_updates.resolve()}'"
    bindir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}"}
    proc = subprocess.Popen([str(bindir / "flower-supernode"), "--insecure", "--superlink", args.superlink,
                             "--node-config", node_config, "--port", str(args.port)], start_new_session=True, env=env)
    try:
        return proc.wait()
    finally:
        stop_group(proc)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so the cleanup in `finally` runs
    return run_command("client", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
