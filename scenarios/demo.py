"""`make demo`: the most complete end-to-end path that exists so far.

Today: render a tiny dataset of each scenario (with grasp demonstrations) and print the
dataset summaries. Later stages of the pipeline (federated NeRF training, grasp training,
evaluation) extend this.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from scenarios.cli import dataset_summary
from scenarios.cli import main as scenarios_main
from scenarios.scenario import SCENARIOS
from scenarios.ycb import resolve_ycb_root
from shared.errors import UserError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scenarios.demo", description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("demo-out"), help="output folder (default: demo-out)")
    parser.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    parser.add_argument("--scenes", default="2", help="scenes per scenario (default: 2)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        ycb_root = str(resolve_ycb_root(args.ycb_root))
    except UserError as e:
        ycb_root = None
        print(f"demo: YCB scenarios skipped: {e}", file=sys.stderr)
    summaries = {}
    start = time.perf_counter()
    for scenario in SCENARIOS:
        if scenario.startswith("ycb") and ycb_root is None:
            continue
        path = args.out / f"{scenario}.mcap"
        cmd = ["render", "--scenario", scenario, "--preset", "tiny", "--scenes", args.scenes, "--seed", "0", "--out", str(path)]
        if ycb_root:
            cmd += ["--ycb-root", ycb_root]
        if scenarios_main(cmd) != 0:
            return 1
        summaries[scenario] = {k: v for k, v in dataset_summary(path).items() if k != "message_counts"}
    print(json.dumps(summaries, indent=2))
    print(f"demo: {len(summaries)} datasets in {args.out}/ in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
