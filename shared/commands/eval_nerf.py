"""`fedgrasp eval-nerf`: novel-view synthesis metrics of a backbone on test-view datasets."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import output_file


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval-nerf",
        help="PSNR / SSIM / LPIPS of a backbone on the table 3.2 test views",
        description="Render the six target views of every test scene from the source views and score them.",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="backbone checkpoint (.safetensors with its .json)")
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        type=Path,
        metavar="TEST.mcap",
        help="test datasets rendered with `scenarios render --test-views`",
    )
    p.add_argument(
        "--views",
        type=int,
        choices=(1, 3),
        help="source views per rendering (default: what the backbone was trained with)",
    )
    p.add_argument("--out", required=True, type=output_file, help="results JSON; PNGs go to <out stem>-renders/")
    p.add_argument(
        "--lpips-weights", type=Path, help="AlexNet weights (torchvision format); default: the torch hub cache"
    )
    p.add_argument("--no-png", action="store_true", help="skip the side-by-side PNGs")
    p.set_defaults(run=run)


def run(args) -> int:
    import torch

    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.metrics.lpips import LpipsUnavailable, load_lpips
    from shared.nerf.build import default_device
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.evaluate import evaluate_dataset, summarise

    for path in args.data:
        if not path.is_file():
            raise UserError(f"dataset not found: {path}")
    device = default_device()
    model, sidecar = load_backbone(args.checkpoint, device)
    views = args.views or int(sidecar.get("views", 3))
    try:
        lpips_model, reason = load_lpips(args.lpips_weights, device=device), None
    except LpipsUnavailable as e:
        lpips_model, reason = None, str(e)
        print(f"eval-nerf: LPIPS unavailable: {reason}", file=sys.stderr)
    png_dir = None if args.no_png else args.out.with_name(f"{args.out.stem}-renders")
    if png_dir is not None:
        png_dir.mkdir(exist_ok=True)
    scores = []
    with torch.no_grad():
        for path in args.data:
            scores += evaluate_dataset(model, path, views, device, png_dir, lpips_model)
    result = summarise(scores, reason)
    result.update(
        {
            "checkpoint": str(args.checkpoint),
            "views": views,
            "step": sidecar.get("step"),
            "vit_pretrained": sidecar.get("vit_pretrained"),
        }
    )
    atomic_write_json(args.out, result)
    m = result["mean"]
    print(
        f"eval-nerf: PSNR {m['psnr']:.2f}  SSIM {m['ssim']:.3f}  LPIPS {m['lpips'] if m['lpips'] is None else round(m['lpips'], 3)}"
        f" -> {args.out}",
        file=sys.stderr,
    )
    return 0
