"""`fedgrasp eval-grasp`: grasp in simulation with the implicit policy on a grasp model (thesis 3.3.3)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import add_compile, add_workers, output_file, positive_int
from shared.config.policy import EXTRA_POLICIES, THESIS_POLICIES
from shared.config.scenario_names import SCENARIOS as SCENARIO_NAMES
from shared.evaluation.baselines import BASELINES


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
    p.add_argument(
        "--language",
        action="store_true",
        help="thesis 5.2 (table 5.7): prism-simple scenes of 2-5 objects, each object prompted by colour and "
        "shape in turn; success and colour/shape/both match of the nearest object, beside the random baseline "
        "(a clip grasp model; confusion matrices as PNGs beside --out)",
    )
    p.add_argument("--clip-model", metavar="DIR|HUB_ID", help="--language: CLIP (default: the grasp model's own)")
    p.add_argument("--out", required=True, type=output_file, help="results JSON")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the episodes a stopped run of the same evaluation finished (kept beside --out until it "
        "completes); without it they are played again",
    )
    add_compile(p)
    add_workers(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.outcomes import RunningRates, save_evaluation
    from shared.evaluation.workers import describe, resolve_workers

    if args.language:
        return _language(args)
    if (args.grasp_model is None) == (args.baseline is None):
        raise UserError("give either --grasp-model or --baseline")
    factory, preset, settings = _model_planner(args) if args.baseline is None else _baseline_planner(args)
    rates = RunningRates(args.out)
    played = {**settings, "preset": preset.name, "scenes": args.scenes, "repeats": args.repeats}
    played |= {"seed": args.seed, "renderer": args.renderer, "scenarios": args.scenarios}
    journal = _journal(args.out, played, args.resume, args.record is not None)
    workers = resolve_workers(args.workers, len(args.scenarios) * args.scenes * args.repeats)
    if workers > 1:
        print(f"eval-grasp: {describe(workers)}", file=sys.stderr)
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
        on_outcome=rates,
        journal=journal,
        workers=workers,
    )
    rates.close()
    result["settings"] = {
        **settings,
        "preset": preset.name,
        "scenes": args.scenes,
        "repeats": args.repeats,
        "seed": args.seed,
        "renderer": args.renderer,
    }
    episodes = save_evaluation(args.out, result)
    if journal is not None:
        journal.remove()
    m = result["mean"]
    print(
        f"eval-grasp: strict success {m['strict_success']['mean']:.2f}, lifted with recovery "
        f"{m['lifted_with_recovery']['mean']:.2f}, percent cleared {m['percent_cleared']['mean']:.2f} -> {args.out} (per object: {episodes.name})",
        file=sys.stderr,
    )
    return 0


def _journal(out: Path, settings: dict, resume: bool, recording: bool):
    """The finished episodes of this evaluation, beside `out` (None while recording: a resumed run would
    lack the recordings of the episodes it does not play again)."""
    from shared.base.errors import UserError
    from shared.evaluation.journal import EpisodeJournal

    path = out.with_name(out.name + ".episodes.jsonl")
    if recording:
        if resume:
            raise UserError("--resume cannot be combined with --record (the kept episodes have no recordings)")
        return None
    if not resume:
        path.unlink(missing_ok=True)
    journal = EpisodeJournal(path, settings)
    if resume and len(journal):
        print(f"eval-grasp: resuming, {len(journal)} episode(s) kept from {path}", file=sys.stderr)
    return journal


def _model_planner(args):
    from shared.config.policy import load_policy_config, policy_path
    from shared.config.presets import get_preset
    from shared.engine.compilation import resolve
    from shared.evaluation.model_planner import model_planner_factory
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    preset = get_preset(args.preset or sidecar.get("preset", "tiny"))
    cfg = load_policy_config(args.policy_config, preset.policy) if args.policy_config else preset.policy
    compile = resolve(args.compile, default_device())
    settings = {
        "compiled": compile,
        "grasp_model": str(args.grasp_model),
        "variant": sidecar.get("variant"),
        "views": model.views,
        "policy": cfg.to_dict(),
        "policy_file": str(policy_path(args.policy_config)) if args.policy_config else None,
    }
    return model_planner_factory(model, cfg, compile=compile), preset, settings


def _baseline_planner(args):
    from shared.base.errors import UserError
    from shared.config.presets import get_preset
    from shared.evaluation.baselines import baseline_factory

    if args.policy_config:
        raise UserError("--policy-config is for the policy on a grasp model; a baseline has none")
    return baseline_factory(args.baseline), get_preset(args.preset or "tiny"), {"baseline": args.baseline}


def _language(args) -> int:
    """Table 5.7: the clip model and the random baseline on the same scenes and repeats."""
    from shared.base.errors import UserError
    from shared.studies.language import language_comparison

    if args.grasp_model is None or args.baseline is not None:
        raise UserError("--language evaluates a clip --grasp-model (the random baseline comes with it)")
    result, table = language_comparison(
        args.grasp_model,
        args.out,
        clip_model=args.clip_model,
        policy_config=args.policy_config,
        preset=args.preset,
        scenes=args.scenes,
        repeats=args.repeats,
        seed=args.seed,
        renderer=args.renderer,
        compile=args.compile,
    )
    print(table)
    ours, random = result["clip"], result["random"]
    line = ", ".join(f"{m} {ours[m]['mean']:.2f}" for m in ("success", "colour", "shape", "both"))
    print(
        f"eval-grasp --language: {line} (random: colour {random['colour']['mean']:.2f}, shape "
        f"{random['shape']['mean']:.2f}, both {random['both']['mean']:.2f}) -> {args.out}",
        file=sys.stderr,
    )
    return 0
