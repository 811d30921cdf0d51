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
    from shared.base.files import atomic_write_json
    from shared.dataset import DatasetReader
    from shared.grasp.landscape import save_landscapes, scene_landscapes
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    reader = DatasetReader(args.data)
    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    result, demo, views = scene_landscapes(model, reader, args.scene, args.object, resolution=args.resolution)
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
            "views": views,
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
