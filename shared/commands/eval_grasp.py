"""`fedgrasp eval-grasp`: grasp in simulation with the implicit policy on a grasp model (thesis 3.3.3)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.cli import output_file, positive_int
from shared.config.policy import EXTRA_POLICIES, THESIS_POLICIES
from shared.evaluation.baselines import BASELINES
from shared.scenario_names import SCENARIOS as SCENARIO_NAMES


def scenario_list(text: str) -> list[str]:
    import argparse

    names = list(SCENARIO_NAMES) if text == "all" else [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in SCENARIO_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown scenario {', '.join(bad) or repr(text)}; valid: all or "
            f"a comma-separated list of {', '.join(SCENARIO_NAMES)}"
        )
    return names


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval-grasp",
        help="simulated grasping: strict success, lifted with recovery, percent cleared",
        description="Per scenario, N test scenes (never used for training) seen from the three fixed "
        "source views, re-rendered after every attempt; the policy's best pose is executed "
        "and a lifted object removed.",
    )
    p.add_argument(
        "--grasp-model", type=Path, help="grasp model (.safetensors from train-grasp); the policy plans on it"
    )
    p.add_argument(
        "--baseline",
        choices=BASELINES,
        help="plan without a model instead: random (a uniformly random pose per attempt) or scripted "
        "(the demonstration planner on the scene's ground truth: an upper bound)",
    )
    p.add_argument("--scenarios", default="all", type=scenario_list, help="all, or e.g. prism-simple,ycb-clutter")
    p.add_argument("--scenes", type=positive_int, default=20, help="test scenes per scenario (default: 20)")
    p.add_argument("--repeats", type=positive_int, default=1, help="policy repeats with seeds K, K+1, ... (default: 1)")
    p.add_argument(
        "--policy-config",
        metavar="NAME|FILE",
        help=f"policy: a thesis table 4.2 row ({', '.join(THESIS_POLICIES)}), one beyond the thesis "
        f"({', '.join(EXTRA_POLICIES)}: pruned; see their files) or a TOML file (from `fedgrasp tune`); "
        "its keys override the preset's policy (default: the preset's)",
    )
    p.add_argument("--preset", help="image size and default policy (default: the grasp model's preset)")
    p.add_argument("--renderer", choices=("tiny", "egl"), default="tiny", help="PyBullet renderer (default: tiny)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    p.add_argument("--seed", type=int, default=0, help="seed of the test scenes and the policy (default: 0)")
    p.add_argument(
        "--record", type=Path, metavar="DIR", help="write one MCAP per episode (observations, candidates, outcomes)"
    )
    p.add_argument("--out", required=True, type=output_file, help="results JSON")
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.errors import UserError
    from shared.evaluation.episode import evaluate_scenarios
    from shared.files import atomic_write_json

    if (args.grasp_model is None) == (args.baseline is None):
        raise UserError("give either --grasp-model or --baseline")
    factory, preset, settings = _model_planner(args) if args.baseline is None else _baseline_planner(args)
    result = evaluate_scenarios(
        args.scenarios,
        args.scenes,
        args.repeats,
        factory,
        args.seed,
        width=preset.render.width,
        height=preset.render.height,
        renderer=args.renderer,
        ycb_root=args.ycb_root,
        record_dir=args.record,
    )
    result["settings"] = {
        **settings,
        "preset": preset.name,
        "scenes": args.scenes,
        "repeats": args.repeats,
        "seed": args.seed,
        "renderer": args.renderer,
    }
    atomic_write_json(args.out, result)
    m = result["mean"]
    print(
        f"eval-grasp: strict success {m['strict_success']['mean']:.2f}, lifted with recovery "
        f"{m['lifted_with_recovery']['mean']:.2f}, percent cleared {m['percent_cleared']['mean']:.2f} -> {args.out}",
        file=sys.stderr,
    )
    return 0


def _model_planner(args):
    from shared.config.policy import load_policy_config, policy_path
    from shared.evaluation.planner import model_planner_factory
    from shared.grasp.model import load_grasp_model
    from shared.nerf.run import default_device
    from shared.presets import get_preset

    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    preset = get_preset(args.preset or sidecar.get("preset", "tiny"))
    cfg = load_policy_config(args.policy_config, preset.policy) if args.policy_config else preset.policy
    settings = {
        "grasp_model": str(args.grasp_model),
        "variant": sidecar.get("variant"),
        "views": model.views,
        "policy": cfg.to_dict(),
        "policy_file": str(policy_path(args.policy_config)) if args.policy_config else None,
    }
    return model_planner_factory(model, cfg), preset, settings


def _baseline_planner(args):
    from shared.errors import UserError
    from shared.evaluation.baselines import baseline_factory
    from shared.presets import get_preset

    if args.policy_config:
        raise UserError("--policy-config is for the policy on a grasp model; a baseline has none")
    return baseline_factory(args.baseline), get_preset(args.preset or "tiny"), {"baseline": args.baseline}
