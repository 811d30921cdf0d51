"""`fedgrasp demo`: the tiny pool / pool-fed / fed comparison (`compare --preset tiny --brief`: every
backbone, both federations, every evaluation and baseline; only pool's diagnosis, no learning
curves), resumable, printing the report's tables at the end. The numbers at this scale are not
meaningful science; `compare --preset tiny` runs the whole comparison."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo", help="the tiny end-to-end comparison (compare --preset tiny) into runs/demo", description=__doc__
    )
    p.add_argument("--run-dir", type=Path, default=Path("runs/demo"), help="output folder (default: runs/demo)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.commands import study

    ycb = ["--ycb-root", args.ycb_root] if args.ycb_root else []
    return study.run(
        study.study_args(["federated", "--preset", "tiny", "--brief", "--run-dir", str(args.run_dir), "--resume", *ycb])
    )
