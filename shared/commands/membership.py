"""`fedgrasp membership`: how much a backbone's weights give away about the images it was trained on
(a membership-inference attack, shared/nerf/membership.py)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import output_file, positive_int


def add_parser(sub) -> None:
    p = sub.add_parser(
        "membership",
        help="membership-inference attack: AUC of training images against unseen ones by reconstruction loss",
        description="Render every view of N member scenes (a site's training data) and N non-member scenes "
        "(the same scenario and cameras, another seed) from its nearest other view; the AUC of telling "
        "them apart by the loss (0.5: no leak), with a bootstrap interval over scenes.",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="backbone checkpoint (.safetensors with its .json)")
    p.add_argument(
        "--members", required=True, type=Path, metavar="TRAIN.mcap", help="a dataset the backbone trained on"
    )
    p.add_argument(
        "--non-members",
        required=True,
        type=Path,
        metavar="UNSEEN.mcap",
        help="the same scenario rendered alike from another seed (scenarios render ... --seed S)",
    )
    p.add_argument("--scenes", type=positive_int, default=20, help="scenes of each (default: 20)")
    p.add_argument("--out", required=True, type=output_file, help="results JSON (per-image losses included)")
    p.set_defaults(run=run)


def run(args) -> int:
    import dataclasses

    import torch
    from tqdm import tqdm

    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.dataset import DatasetReader
    from shared.nerf.build import default_device
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.membership import attack, image_losses

    readers = {}
    for name, path in (("--members", args.members), ("--non-members", args.non_members)):
        if not path.is_file():
            raise UserError(f"{name}: dataset not found: {path}")
        readers[name] = DatasetReader(path)
    views = [r.info["views_per_scene"] for r in readers.values()]
    if views[0] != views[1]:
        raise UserError(f"--members has {views[0]} views per scene, --non-members {views[1]}: render them alike")
    device = default_device()
    model, _ = load_backbone(args.checkpoint, device)
    with torch.no_grad(), tqdm(total=2 * args.scenes * views[0], desc="membership", unit="image") as bar:
        members = image_losses(model, args.members, args.scenes, device, bar)
        non_members = image_losses(model, args.non_members, args.scenes, device, bar)
    result = attack(members, non_members)
    result.update(
        checkpoint=str(args.checkpoint),
        member_data=str(args.members),
        non_member_data=str(args.non_members),
        losses={
            "members": [dataclasses.asdict(x) for x in members],
            "non_members": [dataclasses.asdict(x) for x in non_members],
        },
    )
    atomic_write_json(args.out, result)
    print(
        f"membership: AUC {result['auc']:.3f} (90% {result['low']:.3f} to {result['high']:.3f}); "
        f"MSE members {result['members']['mean_mse']:.5f}, non-members {result['non_members']['mean_mse']:.5f} -> {args.out}",
        file=sys.stderr,
    )
    return 0
