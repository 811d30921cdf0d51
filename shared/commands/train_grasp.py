"""`fedgrasp train-grasp`: train a grasp value model (readout on a frozen backbone, or jointly)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import positive_int, vit_weights_arg


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train-grasp",
        help="train a grasp value model on demonstrations",
        description="Train a grasp value model on datasets with demonstrations (prism-simple in the thesis). "
        "base: backbone from scratch, trained jointly; grasp: frozen --backbone, pose loss; "
        "dgrasp: frozen --backbone, pose + trajectory loss; clip: dgrasp's losses with a CLIP-conditioned "
        "readout and a generated prompt per demonstration (--clip-model, 1 view).",
    )
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        type=Path,
        metavar="F.mcap",
        help="training datasets with demonstrations (scenarios render)",
    )
    p.add_argument(
        "--variant", required=True, choices=("base", "grasp", "dgrasp", "clip"), help="which of the thesis's models"
    )
    p.add_argument("--views", type=int, choices=(1, 3), default=1, help="source views per sample (default: 1)")
    p.add_argument("--backbone", type=Path, help="trained backbone (.safetensors) for grasp and dgrasp")
    p.add_argument("--preset", default="tiny", help="tiny, small or paper (default: tiny)")
    p.add_argument("--steps", type=positive_int, help="optimisation steps (default: the preset's)")
    p.add_argument("--run-dir", required=True, type=Path, help="run directory (config, metrics.jsonl, checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    p.add_argument(
        "--seed", type=int, default=None, help="seed of sample, negative and perturbation draws (default: 0)"
    )
    p.add_argument(
        "--vit-weights",
        type=vit_weights_arg,
        metavar="FILE|HUB_ID",
        help="base variant: pretrained ViT (timm key names), a safetensors file or a hub id",
    )
    p.add_argument(
        "--clip-model",
        metavar="DIR|HUB_ID",
        help="clip variant: CLIP (a Hugging Face CLIPModel directory, or a hub id fetched when online, "
        "e.g. openai/clip-vit-base-patch32)",
    )
    p.add_argument(
        "--other-objects",
        choices=("negatives", "ignored"),
        default="negatives",
        help="clip variant: the grasps demonstrated on the scene's other objects are negatives for the prompt "
        "(default) or left out (the thesis does not say)",
    )
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.config.presets import get_preset
    from shared.grasp.readout_run import train_grasp_run

    preset = get_preset(args.preset)
    for path in [
        *args.data,
        *([args.backbone] if args.backbone else []),
        *([args.vit_weights] if args.vit_weights else []),
    ]:
        if not path.is_file():
            raise UserError(f"file not found: {path}")
    if args.variant != "base" and args.vit_weights is not None:
        raise UserError("--vit-weights is for --variant base; grasp and dgrasp keep the ViT of their --backbone")
    if args.variant == "base" and args.backbone is not None:
        raise UserError("--variant base trains its backbone from scratch; --backbone is for grasp and dgrasp")
    args.run_dir.mkdir(parents=True, exist_ok=True)
    final = train_grasp_run(
        args.data,
        args.variant,
        args.views,
        preset,
        args.run_dir,
        backbone=args.backbone,
        steps=args.steps,
        resume=args.resume,
        seed=args.seed,
        vit_weights=args.vit_weights,
        clip_model=args.clip_model,
        other_objects=args.other_objects,
    )
    print(f"train-grasp: grasp model written to {final}", file=sys.stderr)
    return 0
