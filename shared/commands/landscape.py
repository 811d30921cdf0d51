"""`fedgrasp landscape`: the grasp-value landscape around a demonstrated grasp, as PNG heat maps."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import positive_int


def add_parser(sub) -> None:
    p = sub.add_parser(
        "landscape",
        help="grasp-value heat maps around a demonstrated grasp (thesis fig. 3.14)",
        description="Perturb a demonstrated grasp along pairs of its translation (±5 cm) and rotation "
        "(±30°) axes and draw the grasp model's values as heat maps.",
    )
    p.add_argument("--grasp-model", required=True, type=Path, help="grasp model (.safetensors from train-grasp)")
    p.add_argument("--data", required=True, type=Path, metavar="F.mcap", help="dataset with demonstrations")
    p.add_argument("--scene", type=int, default=0, help="scene number in the file (default: 0)")
    p.add_argument("--object", type=int, help="object index of the demonstration (default: the first demonstrated)")
    p.add_argument("--resolution", type=positive_int, default=21, help="grid points per axis (default: 21)")
    p.add_argument("--out", required=True, type=Path, help="folder for the PNGs and landscape.json")
    p.set_defaults(run=run)


def run(args) -> int:
    import torch

    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.dataset import DatasetReader
    from shared.grasp.landscape import landscapes, save_landscapes
    from shared.grasp.model import load_grasp_model, observation_value_fn
    from shared.nerf.build import default_device
    from shared.nerf.data import view_tensors

    reader = DatasetReader(args.data)
    if not 0 <= args.scene < len(reader):
        raise UserError(f"--scene {args.scene}: {args.data} has scenes 0..{len(reader) - 1}")
    device = default_device()
    model, sidecar = load_grasp_model(args.grasp_model, device)
    roles = [v.get("label") for v in next(r for i, r in enumerate(reader.records()) if i == args.scene)["views"]]
    sources = [i for i, role in enumerate(roles) if role == "source"] or list(range(min(3, len(roles))))
    scene = reader.scene(args.scene, views=sources)
    demos = [d for d in scene.demos if args.object is None or d.object_index == args.object]
    if not demos:
        have = sorted({d.object_index for d in scene.demos})
        raise UserError(f"scene {args.scene} has no demonstration of object {args.object}; demonstrated: {have}")
    demo = demos[0]
    views = {k: v.to(device) for k, v in view_tensors(scene.views).items()}
    if model.views == 3 and len(scene.views) != 3:
        raise UserError(f"a 3-view model needs 3 views; scene {args.scene} has {len(scene.views)}")
    value_fn = observation_value_fn(model, views["images"], views["K"], views["camera_from_world"])
    pos = torch.tensor(demo.grasp.position, dtype=torch.float32, device=device)
    quat = torch.tensor(demo.grasp.quaternion, dtype=torch.float32, device=device)
    result = landscapes(value_fn, pos, quat, resolution=args.resolution)
    title = f"{sidecar['variant']} {model.views}v, scene {args.scene}, object {demo.object_index}"
    paths = save_landscapes(result, args.out, title)
    centre = args.resolution // 2
    atomic_write_json(
        args.out / "landscape.json",
        {
            "grasp_model": str(args.grasp_model),
            "data": str(args.data),
            "scene": args.scene,
            "object": demo.object_index,
            "grasp": demo.grasp.as_array().tolist(),
            "views": len(scene.views),
            "resolution": args.resolution,
            "pairs": {
                f"{a}/{b}": {
                    "values": g["values"].tolist(),
                    "centre": float(g["values"][centre, centre]),
                    "max": float(g["values"].max()),
                    "min": float(g["values"].min()),
                }
                for (a, b), g in result.items()
            },
        },
    )
    print(f"landscape: {len(paths)} PNGs in {args.out}", file=sys.stderr)
    return 0
