"""`fedgrasp train-nerf`: train an mVNeRF backbone on local data (over the pooled scenarios: `pool`)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import positive_int, vit_weights_arg


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train-nerf",
        help="train an mVNeRF backbone on local datasets",
        description="Train an mVNeRF backbone on one or more datasets; pooled over the four scenarios this is the `pool` backbone.",
    )
    p.add_argument(
        "--data", nargs="+", required=True, type=Path, metavar="F.mcap", help="training datasets (scenarios render)"
    )
    p.add_argument("--views", type=int, choices=(1, 3), default=3, help="source views per sample (default: 3)")
    p.add_argument("--preset", default="tiny", help="tiny, small or paper (default: tiny)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=positive_int, help="optimisation steps (default: the preset's)")
    length.add_argument("--epochs", type=positive_int, help="passes over the scenes instead of --steps")
    p.add_argument("--run-dir", required=True, type=Path, help="run directory (config, metrics.jsonl, checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    p.add_argument("--seed", type=int, default=None, help="seed of view, ray and sample draws (default: 0)")
    p.add_argument(
        "--vit-weights",
        type=vit_weights_arg,
        metavar="FILE|HUB_ID",
        help="pretrained ViT (timm key names): a safetensors file or a hub id; default: random init",
    )
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.config.presets import get_preset
    from shared.nerf.backbone_run import train_run

    preset = get_preset(args.preset)
    for path in args.data:
        if not path.is_file():
            raise UserError(f"dataset not found: {path}")
    if args.vit_weights is not None and not args.vit_weights.is_file():
        raise UserError(f"--vit-weights: file not found: {args.vit_weights}")
    args.run_dir.mkdir(parents=True, exist_ok=True)
    final = train_run(
        args.data,
        args.views,
        preset,
        args.run_dir,
        steps=args.steps,
        epochs=args.epochs,
        resume=args.resume,
        seed=args.seed,
        vit_weights=args.vit_weights,
    )
    print(f"train-nerf: backbone written to {final}", file=sys.stderr)
    return 0
