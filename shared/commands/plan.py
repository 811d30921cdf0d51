"""`fedgrasp plan`: ranked grasp poses from a user's own calibrated RGB images (the real-robot path)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import add_compile, output_file, positive_int
from shared.config.policy import EXTRA_POLICIES, THESIS_POLICIES


def add_parser(sub) -> None:
    p = sub.add_parser(
        "plan",
        help="grasp poses from your own calibrated camera images",
        description="Run the implicit policy on calibrated RGB images and write the best TCP poses. "
        "The calibration JSON format and frame conventions are in shared/grasp/calibration.py "
        "and the README.",
    )
    p.add_argument("--grasp-model", required=True, type=Path, help="grasp model (.safetensors from train-grasp)")
    p.add_argument(
        "--image",
        action="append",
        type=Path,
        metavar="IMG.png",
        help="an RGB image (repeat: three for the thesis's setup); with --calibration",
    )
    p.add_argument("--calibration", type=Path, help="cameras JSON: intrinsics and world_to_camera per image")
    p.add_argument(
        "--transforms",
        type=Path,
        metavar="transforms.json",
        help="instead of --image/--calibration: a nerfstudio / instant-ngp transforms.json (pinhole), all its frames",
    )
    p.add_argument("--top", type=positive_int, default=5, help="poses to write, best first (default: 5)")
    p.add_argument(
        "--policy-config",
        metavar="NAME|FILE",
        help=f"policy: a thesis table 4.2 row ({', '.join(THESIS_POLICIES)}), one beyond the thesis "
        f"({', '.join(EXTRA_POLICIES)}: pruned; see their files) or a TOML file (from `fedgrasp tune`); "
        "its keys override the preset's policy (default: the preset's)",
    )
    p.add_argument(
        "--preset", default="paper", help="preset whose policy settings to use without --policy-config (default: paper)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the initial candidates (default: 0)")
    p.add_argument(
        "--prompt",
        help='clip grasp models: the object to grasp, e.g. "pick up the red L-shape" (thesis 5.2)',
    )
    p.add_argument("--clip-model", metavar="DIR|HUB_ID", help="--prompt: CLIP (default: the grasp model's own)")
    p.add_argument("--out", required=True, type=output_file, help="poses JSON")
    add_compile(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.config.policy import load_policy_config, policy_path
    from shared.config.presets import get_preset
    from shared.grasp.calibration import load_observation, load_transforms_observation
    from shared.grasp.model import load_grasp_model
    from shared.grasp.planning import grasps_json, plan_grasps
    from shared.nerf.build import default_device

    base = get_preset(args.preset).policy
    cfg = load_policy_config(args.policy_config, base) if args.policy_config else base
    if args.transforms is not None:
        if args.image or args.calibration:
            raise UserError("give --transforms or --image with --calibration, not both")
        observation = load_transforms_observation(args.transforms)
    elif args.image and args.calibration:
        observation = load_observation(args.image, args.calibration)
    else:
        raise UserError("the views: --image (repeatable) with --calibration, or --transforms transforms.json")
    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    language = _language(args, sidecar, observation)
    from shared.engine.compilation import resolve

    compile = resolve(args.compile, default_device())
    ranked = plan_grasps(
        model,
        observation.images,
        observation.K,
        observation.camera_from_world,
        cfg,
        args.seed,
        language=language,
        compile=compile,
    )
    atomic_write_json(
        args.out,
        {
            "frame": "world (the calibration's world frame; metres)",
            "tcp": "TCP pose: +z approach, +x closing direction of the fingers; fingertips 20 mm beyond the TCP",
            "grasp_model": str(args.grasp_model),
            "images": list(observation.names),
            "policy": cfg.to_dict(),
            "policy_file": str(policy_path(args.policy_config)) if args.policy_config else None,
            "seed": args.seed,
            "prompt": args.prompt,
            "grasps": grasps_json(ranked.top(args.top)),
        },
    )
    best = ranked.values[0].item()
    print(f"plan: {min(args.top, len(ranked))} poses (best value {best:.3f}) -> {args.out}", file=sys.stderr)
    return 0


def _language(args, sidecar: dict, observation):
    """The prompt's inputs for a clip model (None for the others); a prompt without one is an error."""
    from shared.base.errors import UserError

    clip_model = sidecar.get("variant") == "clip"
    if clip_model != (args.prompt is not None):
        raise UserError(
            "a clip grasp model needs --prompt"
            if clip_model
            else "--prompt is for clip grasp models (train-grasp --variant clip)"
        )
    if not clip_model:
        return None
    from shared.grasp.language import observation_language
    from shared.language.clip import load_clip
    from shared.language.prompts import strip_article
    from shared.nerf.build import default_device

    clip = load_clip(args.clip_model or sidecar.get("clip_model") or "", default_device())
    images, K, cfw = observation.images, observation.K, observation.camera_from_world
    return observation_language(clip, images, K, cfw, strip_article(args.prompt))
