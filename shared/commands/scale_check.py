"""`fedgrasp scale-check`: one backbone, readout and policy step at a preset's full scale, measured
(`shared.studies.scale_check`); `make paper-check` runs it on CUDA at `paper`."""

from __future__ import annotations

import sys

from shared.base.cli import add_compile, output_file, positive_int


def add_parser(sub) -> None:
    p = sub.add_parser(
        "scale-check",
        help="one training and one policy step at a preset's full scale: seconds, memory, FLOPs",
        description="Render one evaluation scene at the preset's image size, then take one mVNeRF training "
        "step, one dGrasp readout step and one policy value step with the preset's networks (random weights) "
        "and print seconds, peak memory and FLOPs of each, and whether each changed what it trains.",
    )
    p.add_argument("--preset", default="paper", help="tiny, small or paper (default: paper)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: cuda if present")
    p.add_argument("--candidates", type=positive_int, default=256, help="policy candidates in the step (default: 256)")
    p.add_argument("--nerf-batch", type=positive_int, default=1, help="samples in the backbone step (default: 1)")
    p.add_argument("--grasp-batch", type=positive_int, default=1, help="samples in the readout step (default: 1)")
    p.add_argument("--out", type=output_file, help="also write the figures as JSON")
    add_compile(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import dataclasses

    import torch

    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.config.presets import get_preset
    from shared.engine.compilation import resolve
    from shared.nerf.build import default_device
    from shared.studies.scale_check import check_steps

    preset = get_preset(args.preset)
    device = default_device() if args.device == "auto" else torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available here")
    compile = resolve(args.compile, device)
    print(f"scale-check: {preset.name} on {device}, compile {'on' if compile else 'off'}", file=sys.stderr)
    figures = check_steps(preset, device, compile, args.candidates, args.nerf_batch, args.grasp_batch)
    print("| step | one step of | s | peak GiB | GFLOP | changed | loss |")
    print("|---|---|---:|---:|---:|---|---:|")
    for f in figures:
        print(
            f"| {f.name} | {f.batch} | {f.seconds:.2f} | {f.peak_gib:.2f} | {f.gflop:,.1f} | {f.changed} | {f.loss:.4g} |"
        )
    if args.out:
        atomic_write_json(
            args.out,
            {
                "preset": preset.name,
                "device": str(device),
                "compiled": compile,
                "steps": [dataclasses.asdict(f) for f in figures],
            },
        )
    failed = [f.name for f in figures if not f.ok()]
    if failed:
        raise UserError(f"step(s) {', '.join(failed)} did not change their weights or gave a non-finite loss")
    return 0
