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
        raise argparse.ArgumentTypeError(f"unknown backbone {', '.join(bad) or repr(text)}; valid: {', '.join(BACKBONES)}")
    return tuple(b for b in BACKBONES if b in names)


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="train and compare the pool, pool-fed and fed backbones; write report.md",
                       description="Render the data, train `pool` locally and run `pool-fed` and `fed` as real federations "
                                   "(server and client processes on 127.0.0.1), evaluate novel views, train a dGrasp 1v "
                                   "readout on each frozen backbone, grasp in simulation, and write report.md.")
    p.add_argument("--preset", default="tiny", help="tiny, small or paper (default: tiny)")
    p.add_argument("--run-dir", required=True, type=Path, help="everything the comparison writes")
    p.add_argument("--only", type=backbone_list, default=("pool", "pool-fed", "fed"), help="e.g. pool,fed (default: all three)")
    p.add_argument("--resume", action="store_true", help="continue a comparison in --run-dir (finished stages are kept)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.set_defaults(run=run)


def run(args) -> int:
    from scenarios.ycb import resolve_ycb_root
    from shared.compare import pipeline as P
    from shared.compare.report import tables_text, write_report
    from shared.errors import UserError
    from shared.presets import get_preset

    preset = get_preset(args.preset)
    run_dir = args.run_dir
    if run_dir.exists() and any(run_dir.iterdir()) and not args.resume:
        raise UserError(f"{run_dir} already holds a comparison; pass --resume to continue it or choose a new --run-dir")
    marker = run_dir / "compare.json"
    if marker.exists():
        import json

        if json.loads(marker.read_text())["preset"] != preset.name:
            raise UserError(f"--resume: {run_dir} was run with another preset")
    run_dir.mkdir(parents=True, exist_ok=True)
    from shared.files import atomic_write_json

    atomic_write_json(marker, {"preset": preset.name})
    ycb_root = str(resolve_ycb_root(args.ycb_root))
    c = P.Comparison(run_dir, preset, args.only, ycb_root)
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: P.render_data(c))
    backbones = {}
    for name in args.only:
        train = (lambda: P.train_pool(c, manifest)) if name == "pool" else (lambda n=name: P.train_federated(c, n))
        backbones[name] = c.stage(f"{name}: backbone", c.path("backbones", f"{name}.json"), train)
    for name, backbone in backbones.items():
        c.stage(f"{name}: novel views", c.path("nvs", f"{name}.json"), lambda: P.evaluate_nvs(c, name, backbone, manifest))
        model = c.stage(f"{name}: grasp training", c.path("grasp", name, "model.safetensors"),
                        lambda: P.train_grasp(c, name, backbone, manifest))
        c.stage(f"{name}: grasp evaluation", c.path("grasp", f"{name}-eval.json"), lambda: P.evaluate_grasping(c, name, model))
        c.stage(f"{name}: landscape", c.path("grasp", f"{name}-landscape", "landscapes.png"),
                lambda: P.draw_landscape(c, name, model, manifest))
    report = write_report(run_dir, preset, args.only)
    print(tables_text(run_dir))
    print(f"compare: report written to {report}", file=sys.stderr)
    return 0
