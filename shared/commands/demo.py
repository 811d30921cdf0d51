"""`fedgrasp demo`: the most complete end-to-end path that exists so far, at the tiny preset.

Today: render a training and a test dataset of every scenario (with grasp demonstrations),
train the `pool` backbone on the pooled training data, and score its novel views.
Federated training, grasp training and evaluation join as they land.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="tiny end-to-end run: render, train the pool backbone, evaluate",
                       description=__doc__)
    p.add_argument("--out", type=Path, default=Path("demo-out"), help="output folder (default: demo-out)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.add_argument("--scenes", default="4", help="training scenes per scenario (default: 4)")
    p.add_argument("--steps", default="200", help="backbone training steps (default: 200)")
    p.set_defaults(run=run)


def run(args) -> int:
    from scenarios.cli import dataset_summary
    from scenarios.cli import main as scenarios_main
    from scenarios.scenario import SCENARIOS
    from scenarios.ycb import resolve_ycb_root
    from shared.commands import main as fedgrasp_main
    from shared.errors import UserError

    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        ycb_root = str(resolve_ycb_root(args.ycb_root))
    except UserError as e:
        ycb_root = None
        print(f"demo: YCB scenarios skipped: {e}", file=sys.stderr)
    scenarios = [s for s in SCENARIOS if ycb_root or not s.startswith("ycb")]
    summaries, train, test = {}, [], []
    for scenario in scenarios:
        for kind, extra in (("train", ["--scenes", args.scenes]), ("test", ["--scenes", "1", "--test-views", "--no-demos"])):
            path = args.out / f"{kind}-{scenario}.mcap"
            cmd = ["render", "--scenario", scenario, "--preset", "tiny", "--seed", "0" if kind == "train" else "1",
                   "--out", str(path), *extra] + (["--ycb-root", ycb_root] if ycb_root else [])
            if scenarios_main(cmd) != 0:
                return 1
            (train if kind == "train" else test).append(str(path))
        summaries[scenario] = {k: v for k, v in dataset_summary(args.out / f"train-{scenario}.mcap").items()
                               if k not in ("message_counts", "schemas")}
    print(json.dumps({"datasets": summaries}, indent=2))
    run_dir = args.out / "pool"
    steps = ["train-nerf", "--data", *train, "--views", "3", "--preset", "tiny", "--steps", args.steps, "--run-dir", str(run_dir)]
    if (run_dir / "config.json").exists():
        steps.append("--resume")
    if fedgrasp_main(steps) != 0:
        return 1
    results = args.out / "pool-nvs.json"
    if fedgrasp_main(["eval-nerf", "--checkpoint", str(run_dir / "model.safetensors"), "--data", *test,
                      "--views", "3", "--out", str(results)]) != 0:
        return 1
    print(json.dumps({"pool_novel_view_synthesis": json.loads(results.read_text())}, indent=2))
    print(f"demo: done in {time.perf_counter() - start:.0f} s; outputs in {args.out}/", file=sys.stderr)
    return 0
