"""`fedgrasp compare`: the pool / pool-fed / fed comparison end to end, with its report."""

from __future__ import annotations

import sys
from pathlib import Path


def backbone_list(text: str) -> tuple[str, ...]:
    import argparse

    from shared.compare.reference import BACKBONES

    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in BACKBONES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown backbone {', '.join(bad) or repr(text)}; valid: {', '.join(BACKBONES)}"
        )
    return tuple(b for b in BACKBONES if b in names)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "compare",
        help="train and compare the pool, pool-fed and fed backbones; write report.md",
        description="Render the data, train `pool` locally and run `pool-fed` and `fed` as real federations "
        "(server and client processes on 127.0.0.1), evaluate novel views, train a dGrasp 1v "
        "readout on each frozen backbone, grasp in simulation, and write report.md.",
    )
    p.add_argument("--preset", default="tiny", help="tiny, small or paper (default: tiny)")
    p.add_argument("--run-dir", required=True, type=Path, help="everything the comparison writes")
    p.add_argument(
        "--only", type=backbone_list, default=("pool", "pool-fed", "fed"), help="e.g. pool,fed (default: all three)"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue a comparison in --run-dir (finished stages are kept)"
    )
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.set_defaults(run=run)


def run(args) -> int:
    from scenarios.ycb import resolve_ycb_root
    from shared.compare.pipeline import run_comparison
    from shared.compare.report import tables_text
    from shared.presets import get_preset

    preset = get_preset(args.preset)
    report = run_comparison(args.run_dir, preset, args.only, str(resolve_ycb_root(args.ycb_root)), args.resume)
    print(tables_text(args.run_dir))
    print(f"compare: report written to {report}", file=sys.stderr)
    return 0
