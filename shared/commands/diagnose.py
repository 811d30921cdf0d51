"""`fedgrasp diagnose`: where a grasp model falls short, measured (the value model, then the policy)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import add_workers, output_file, positive_int
from shared.commands.eval_grasp import scenario_list
from shared.evaluation import seed_streams

HELD_OUT_SCENE_SEED = seed_streams.DIAGNOSIS  # episode scenes for diagnosis: neither test nor tuning scenes


def add_parser(sub) -> None:
    p = sub.add_parser(
        "diagnose",
        help="is the value model right, is the policy right: ranks of held-out demonstrations, "
        "the ascent from them, and the policy started at verified grasps",
        description="1. On held-out scenes with demonstrations (--data, e.g. `scenarios render --scenario "
        "prism-simple --seed 7`): each demonstrated grasp's value against training-style negatives, and how "
        "far the policy's ascent started at it drifts. 2. In simulation (scenes of the evaluation stream at "
        f"seed {HELD_OUT_SCENE_SEED} by default, not the test scenes): the policy as evaluated, with the value and the "
        "distance to the nearest object of what it executes, and the same policy started at the scripted "
        "planner's verified grasps (--scene-seed).",
    )
    p.add_argument("--grasp-model", required=True, type=Path, help="grasp model (.safetensors from train-grasp)")
    p.add_argument("--data", required=True, type=Path, metavar="F.mcap", help="held-out scenes with demonstrations")
    p.add_argument("--data-scenes", type=positive_int, help="use only the first N scenes of --data (default: all)")
    p.add_argument("--negatives", type=positive_int, default=191, help="negatives per demonstration (default: 191)")
    p.add_argument("--near", type=int, default=24, help="of them near the demonstration (default: 24)")
    p.add_argument("--scenarios", default="prism-simple", type=scenario_list, help="episodes' scenarios")
    p.add_argument("--scenes", type=int, default=10, help="episodes per scenario and planner; 0: none (default: 10)")
    p.add_argument("--policy-config", metavar="NAME|FILE", help="policy (as eval-grasp; default: the preset's)")
    p.add_argument("--preset", help="image size and default policy (default: the grasp model's preset)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.add_argument("--seed", type=int, default=0, help="seed of the negatives and the policy (default: 0)")
    p.add_argument(
        "--scene-seed",
        type=int,
        default=HELD_OUT_SCENE_SEED,
        help=f"seed of the episodes' scenes (default: {HELD_OUT_SCENE_SEED}; 0 would be eval-grasp's test scenes)",
    )
    p.add_argument("--out", required=True, type=output_file, help="results JSON")
    add_workers(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.base.files import atomic_write_json
    from shared.config.policy import load_policy_config
    from shared.config.presets import get_preset
    from shared.grasp.held_out_value import demonstration_diagnostics
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    if not 0 <= args.near <= args.negatives:
        raise UserError(f"--near must be between 0 and --negatives ({args.negatives}), got {args.near}")
    if args.scenes < 0:
        raise UserError(f"--scenes must be >= 0, got {args.scenes}")
    if not args.data.is_file():
        raise UserError(f"no such dataset: {args.data}")
    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    preset = get_preset(args.preset or sidecar.get("preset", "tiny"))
    cfg = load_policy_config(args.policy_config, preset.policy) if args.policy_config else preset.policy
    value = demonstration_diagnostics(
        model, [args.data], cfg, scenes=args.data_scenes, negatives=args.negatives, near=args.near, seed=args.seed
    )
    if value["demonstrations"] == 0:
        raise UserError(f"{args.data} holds no demonstrations (render it without --no-demos)")
    result = {
        "value": value,
        "policy": _policy_diagnostics(model, cfg, preset, args) if args.scenes else None,
        "settings": {
            "grasp_model": str(args.grasp_model),
            "data": str(args.data),
            "policy": cfg.to_dict(),
            "scene_seed": args.scene_seed,
            "seed": args.seed,
        },
    }
    atomic_write_json(args.out, result)
    print(_headline(result), file=sys.stderr)
    return 0


def _policy_diagnostics(model, cfg, preset, args) -> dict:
    from shared.evaluation.inspecting_planner import policy_diagnostics
    from shared.evaluation.workers import describe, resolve_workers

    workers = resolve_workers(args.workers, len(args.scenarios) * args.scenes)
    if workers > 1:
        print(f"diagnose: {describe(workers)}", file=sys.stderr)
    return policy_diagnostics(
        model,
        cfg,
        args.scenarios,
        args.scenes,
        args.seed,
        width=preset.render.width,
        height=preset.render.height,
        scene_seed=args.scene_seed,
        ycb_root=args.ycb_root,
        workers=workers,
    )


def _headline(result: dict) -> str:
    v = result["value"]
    line = (
        f"diagnose: {v['demonstrations']} demonstrations; beaten by {v['beaten_by_near']['mean']:.2f} of near and "
        f"{v['beaten_by_uniform']['mean']:.2f} of uniform negatives, best of all {v['best_of_all']['mean']:.2f}; "
        f"ascent from them drifts {v['drift_m']['median'] * 100:.1f} cm / {v['drift_deg']['median']:.0f} deg (median)"
    )
    if result["policy"]:
        p = result["policy"]
        line += (
            f"; strict success {p['uniform_start']['mean']['strict_success']['mean']:.2f} from uniform, "
            f"{p['demonstration_start']['mean']['strict_success']['mean']:.2f} from verified grasps"
        )
    return line
