"""`fedgrasp study NAME`: one of the thesis's experiments end to end, resumable, with a report.md
that prints the thesis's numbers beside ours (`compare` is `study federated`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.base.cli import add_workers, positive_int, vit_weights_arg

STUDIES = {
    "views": "1-view vs 3-view mVNeRF trained on prism-simple: novel views in the four scenarios (table 3.3)",
    "variants": "base grasp, mVNeRF grasp, mVNeRF dGrasp, 1 and 3 views: simulated grasping (tables 3.5/3.6, 4.3/4.4)",
    "federated": "pool / pool-fed / fed backbones: novel views and dGrasp grasping (tables 5.1-5.5)",
    "convergence": "pool / pool-fed / fed over rounds: novel views and probe grasp success at chosen rounds "
    "(beyond the thesis)",
    "privacy": "pool-fed / fed under central differential privacy at several noise levels: ε, novel views, probe "
    "grasp success and a membership-inference attack's AUC (beyond the thesis)",
}
STUDIES["bandwidth"] = (
    "fed with each update codec: bytes on the wire per round, novel views and probe grasp success (beyond the thesis)"
)
DATA_FROM = ("convergence", "privacy", "bandwidth")  # the studies that can reuse a comparison's data and models


def backbone_list(text: str) -> tuple[str, ...]:
    from shared.studies.reference import BACKBONES

    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in BACKBONES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown backbone {', '.join(bad) or repr(text)}; valid: {', '.join(BACKBONES)}"
        )
    return tuple(b for b in BACKBONES if b in names)


def add_options(p: argparse.ArgumentParser) -> None:
    """The options of every study, and those of the federated one (None when not given)."""
    p.add_argument("--preset", default="tiny", help="tiny, small or paper (default: tiny)")
    p.add_argument("--run-dir", required=True, type=Path, help="everything the study writes")
    p.add_argument("--resume", action="store_true", help="continue the study in --run-dir (finished stages are kept)")
    p.add_argument("--ycb-root", help="YCB objects (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    add_workers(p)
    p.add_argument(
        "--vit-weights",
        type=vit_weights_arg,
        default=argparse.SUPPRESS,  # not given: `default_vit_weights`
        metavar="FILE|HUB_ID|none",
        help="pretrained ViT (timm key names) for every backbone and base grasp model: a safetensors file or a "
        "hub id; default: the thesis's ImageNet ViT when 'fedgrasp weights' has fetched it, else random init",
    )
    conv = p.add_argument_group("convergence, privacy and bandwidth studies")
    conv.add_argument(
        "--data-from",
        type=Path,
        metavar="DIR",
        help="use the data (and the models it has) of a comparison's run directory (same preset) instead of "
        "rendering and training them again",
    )
    fed = p.add_argument_group("federated study")
    fed.add_argument(
        "--views",
        type=int,
        choices=(1, 3),
        help="source views of backbones and readouts (default: 1; also convergence)",
    )
    fed.add_argument("--only", type=backbone_list, help="e.g. pool,fed (default: all three)")
    fed.add_argument(
        "--brief",
        action="store_true",
        default=None,
        help="the demo's extent: every backbone, federation, evaluation and baseline, but only pool's diagnosis "
        "and no learning curves",
    )
    for flag, which in (("--grasp-scenes", "prism-simple"), ("--other-grasp-scenes", "each other scenario")):
        fed.add_argument(
            flag,
            type=positive_int,
            metavar="N",
            help=f"test scenes of {which} in the grasping evaluation (default: the preset's); more than a "
            "finished run has grows its evaluations with new scenes of the same stream, playing only those",
        )
    fed.add_argument(
        "--policy-config",
        metavar="NAME|FILE",
        help="grasp stage's policy: a table 4.2 row or a TOML file (default: mvnerf-dgrasp-<views>v)",
    )


def add_parser(sub) -> None:
    p = sub.add_parser(
        "study",
        help="rerun one of the thesis's experiments (views, variants, federated); write report.md",
        description="Render the data, train and evaluate what the experiment compares, and write report.md "
        "with the thesis's numbers beside ours. " + " ".join(f"{k}: {v}." for k, v in STUDIES.items()),
    )
    p.add_argument("name", choices=tuple(STUDIES), help="which experiment")
    add_options(p)
    p.set_defaults(run=run)


def study_args(argv: list[str]) -> argparse.Namespace:
    """`study`'s arguments parsed as its command line would be (for `demo`)."""
    p = argparse.ArgumentParser(prog="fedgrasp study")
    p.add_argument("name", choices=tuple(STUDIES))
    add_options(p)
    return p.parse_args(argv)


def run(args) -> int:
    from scenarios.ycb import resolve_ycb_root
    from shared.base.errors import UserError
    from shared.config.presets import get_preset
    from shared.studies.report import tables_text
    from shared.studies.stages import Setup

    preset = get_preset(args.preset)
    args.run_dir = args.run_dir.expanduser().resolve()  # its manifest's paths then hold from any folder
    given = [
        f"--{k.replace('_', '-')}"
        for k in ("only", "policy_config", "brief", "grasp_scenes", "other_grasp_scenes")
        if getattr(args, k, None) is not None
    ]
    given += ["--views"] if args.views is not None and args.name not in ("federated", *DATA_FROM) else []
    if args.name != "federated" and given:
        raise UserError(f"{', '.join(given)}: an option of the federated study only")
    if args.data_from is not None and args.name not in DATA_FROM:
        raise UserError("--data-from: an option of the convergence, privacy and bandwidth studies only")
    if args.policy_config is not None:
        from shared.config.policy import load_policy_config

        load_policy_config(args.policy_config, preset.policy)  # a bad file fails now, not after training
    if not hasattr(args, "vit_weights"):
        args.vit_weights = default_vit_weights(preset)
    if args.vit_weights is not None:
        from shared.nerf.build import check_vit_weights

        check_vit_weights(preset, args.vit_weights)
        print(f"study: every backbone starts from the ViT weights {args.vit_weights}", file=sys.stderr)
    setup = Setup(
        preset,
        str(resolve_ycb_root(args.ycb_root)),
        args.vit_weights.resolve() if args.vit_weights else None,
        workers=args.workers,
    )
    report = run_study(args, setup)
    print(tables_text(args.run_dir))
    print(f"study {args.name}: report written to {report}", file=sys.stderr)
    return 0


def default_vit_weights(preset) -> Path | None:
    """The thesis's ImageNet ViT-B/16 when it is in the hub cache and the preset's ViT is a ViT-B/16
    (paper); else None (random initialisation), said on stderr."""
    from dataclasses import replace

    from shared.base.pretrained import cached_vit_weights
    from shared.config.nerf import ViTConfig

    cached, vit = cached_vit_weights(), preset.nerf.encoder.vit
    fits = replace(vit, image_size=ViTConfig().image_size) == ViTConfig()  # a ViT-B/16 at any input size
    if cached is None:
        print("study: ViT from random initialisation ('fedgrasp weights vit' fetches the thesis's)", file=sys.stderr)
    elif not fits:
        print(
            f"study: ViT from random initialisation (the {preset.name} preset's ViT is smaller than ViT-B/16)",
            file=sys.stderr,
        )
    return cached if fits else None


def run_study(args, setup) -> Path:
    if args.name == "views":
        from shared.studies.views import run_views_study

        return run_views_study(args.run_dir, setup, args.resume)
    if args.name == "variants":
        from shared.studies.variants import run_variants_study

        return run_variants_study(args.run_dir, setup, args.resume)
    if args.name == "convergence":
        from shared.studies.convergence import run_convergence

        return run_convergence(args.run_dir, setup, args.resume, args.data_from, args.views or 1)
    if args.name == "bandwidth":
        from shared.studies.bandwidth import run_bandwidth

        return run_bandwidth(args.run_dir, setup, args.resume, args.data_from, args.views or 1)
    if args.name == "privacy":
        from shared.studies.privacy import run_privacy

        return run_privacy(args.run_dir, setup, args.resume, args.data_from, args.views or 1)
    from shared.studies.comparison.compare import run_comparison
    from shared.studies.reference import BACKBONES

    scenes = (args.grasp_scenes, args.other_grasp_scenes)
    return run_comparison(
        args.run_dir, setup, args.only or BACKBONES, args.resume, args.views or 1, args.policy_config, bool(args.brief),
        scenes,
    )  # fmt: skip
