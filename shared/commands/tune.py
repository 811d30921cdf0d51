"""`fedgrasp tune`: Bayesian search of the policy's settings on held-out scenes (thesis table 4.1)."""

from __future__ import annotations

import sys
from pathlib import Path

from shared.base.cli import add_compile, add_workers, output_file, positive_int


def add_parser(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="tune the policy's steps and learning rates (optuna GP sampler)",
        description="Search steps 8-32, lr_t 0-0.4, decay_t 0-1, lr_r 0-1.57, decay_r 0-1 for the best "
        "strict success on held-out scenes; writes a policy TOML that eval-grasp and plan load.",
    )
    p.add_argument("--grasp-model", required=True, type=Path, help="grasp model (.safetensors from train-grasp)")
    p.add_argument(
        "--data",
        required=True,
        type=Path,
        metavar="HELDOUT.mcap",
        help="held-out scenes (not used for training), rebuilt in simulation",
    )
    p.add_argument("--scenes", type=positive_int, help="use only the first N scenes of --data")
    p.add_argument("--trials", type=positive_int, default=60, help="optuna trials (default: 60, the thesis's)")
    p.add_argument("--repeats", type=positive_int, default=1, help="policy seeds per trial (default: 1)")
    p.add_argument("--preset", help="image size and candidate count (default: the grasp model's preset)")
    p.add_argument("--ycb-root", help="YCB objects for YCB scenes")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampler and the policy (default: 0)")
    p.add_argument("--out", required=True, type=output_file, help="best policy TOML; the history goes beside it")
    add_compile(p)
    add_workers(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from tqdm import tqdm

    from shared.base.errors import UserError
    from shared.config.policy import save_policy_config
    from shared.config.presets import get_preset
    from shared.engine.compilation import resolve
    from shared.evaluation.model_planner import model_planner_factory
    from shared.evaluation.tuning import held_out_records, plot_history, suggest, tune
    from shared.evaluation.workers import describe, resolve_workers
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    model, sidecar = load_grasp_model(args.grasp_model, default_device())
    compile = resolve(args.compile, default_device())
    preset = get_preset(args.preset or sidecar.get("preset", "tiny"))
    records = held_out_records(args.data)[: args.scenes]
    if not records:
        raise UserError(f"{args.data} holds no scenes with objects")
    workers = resolve_workers(args.workers, len(records) * args.repeats)
    if workers > 1:
        print(f"tune: {describe(workers)}", file=sys.stderr)
    bar = tqdm(total=args.trials, desc="tune", unit="trial", disable=None)

    def progress(study, trial):
        bar.update(1)
        bar.set_postfix(best=f"{study.best_value:.2f}")

    try:
        study = tune(
            records,
            lambda cfg, seed: model_planner_factory(model, cfg, compile=compile)(seed),
            preset.policy,
            args.trials,
            args.repeats,
            args.seed,
            preset.render.width,
            preset.render.height,
            args.ycb_root,
            progress,
            workers,
        )
    finally:
        bar.close()
    best = suggest(study.best_trial, preset.policy)
    save_policy_config(best, args.out)
    stem = args.out.with_suffix("")
    save_history(Path(f"{stem}-history.json"), args, study, best, len(records))
    plot_history(study, Path(f"{stem}-history.png"))
    print(f"tune: best strict success {study.best_value:.2f} after {args.trials} trials -> {args.out}", file=sys.stderr)
    return 0


def save_history(path: Path, args, study, best, scenes: int) -> None:
    from shared.base.files import atomic_write_json
    from shared.evaluation.tuning import history

    atomic_write_json(path, {
        "grasp_model": str(args.grasp_model), "data": str(args.data), "scenes": scenes, "repeats": args.repeats,
        "seed": args.seed, "objective": "strict_success", "best_value": study.best_value, "best": best.to_dict(),
        "trials": history(study),
    })  # fmt: skip
