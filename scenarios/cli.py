"""`scenarios`: render scenario datasets to MCAP, summarise them, fetch the YCB objects."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from scenarios.dataset import RenderJob, render_dataset
from scenarios.ycb import default_ycb_root
from shared.base.cli import ArgumentParser, add_offline, positive_int, run_command
from shared.base.errors import UserError
from shared.base.network import offline
from shared.config.presets import PRESETS, get_preset
from shared.config.scenario_names import SCENARIOS
from shared.dataset import DatasetReader

INFO_KEYS = ("scenario", "preset", "seed", "scenes", "views_per_scene", "width", "height", "demos", "objects")


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="scenarios", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    r = sub.add_parser(
        "render",
        help="render scenes of one scenario into an MCAP dataset",
        description="Render N scenes of a scenario (RGB, depth, object ids, cameras, grasp demonstrations) into one MCAP file.",
    )
    r.add_argument("--scenario", required=True, help=f"one of: {', '.join(SCENARIOS)}")
    r.add_argument("--scenes", type=positive_int, help="number of scenes (default: the preset's training scenes)")
    r.add_argument("--views", type=positive_int, help="random views per scene (default: the preset's)")
    r.add_argument("--preset", default="tiny", help=f"one of: {', '.join(PRESETS)} (default: tiny)")
    r.add_argument("--seed", type=int, default=0, help="dataset seed (default: 0)")
    r.add_argument(
        "--first-scene",
        type=int,
        default=0,
        metavar="K",
        help="render scenes K..K+N-1, for shards of one large dataset (default: 0)",
    )
    r.add_argument("--out", required=True, type=Path, help="output .mcap file")
    r.add_argument("--workers", type=positive_int, default=1, help="parallel rendering processes (default: 1)")
    r.add_argument("--test-views", action="store_true", help="render the 3 source + 6 target views of thesis table 3.2")
    r.add_argument("--renderer", default="tiny", help="PyBullet renderer: tiny (CPU, default) or egl")
    r.add_argument("--ycb-root", help="YCB object folder (default: $FEDGRASP_YCB_ROOT, else the per-user cache)")
    r.add_argument("--no-demos", action="store_true", help="skip grasp demonstrations (e.g. NVS test sets)")

    i = sub.add_parser(
        "info", help="print a dataset's summary as JSON", description="Print a dataset's summary as JSON."
    )
    i.add_argument("path", type=Path, help="dataset .mcap file")

    e = sub.add_parser(
        "export",
        help="write one scene's calibrated views for other NeRF tools",
        description="Write one scene's views, depths and camera poses as a nerfstudio / instant-ngp folder "
        "(images/, depths/, transforms.json; OpenGL camera axes), e.g. to train nerfacto or splatfacto on it "
        "as a baseline. The conventions are in shared/dataset/transforms_json.py.",
    )
    e.add_argument("path", type=Path, help="dataset .mcap file")
    e.add_argument("--format", choices=("nerfstudio",), default="nerfstudio", help="the format (default: nerfstudio)")
    e.add_argument("--scene", type=int, default=0, metavar="K", help="the scene's index in the file (default: 0)")
    e.add_argument("--out", required=True, type=Path, help="a new (or empty) folder")

    f = sub.add_parser(
        "fetch-ycb",
        help="download the YCB object set",
        description="Download and unpack the YCB objects for PyBullet (resumable, atomic).",
    )
    f.add_argument("--root", type=Path, default=None, help=f"install folder (default: {default_ycb_root()})")
    f.add_argument(
        "--url",
        default=None,
        help="archive URL (default: $FEDGRASP_YCB_URL, else the pinned pybullet-object-models commit)",
    )
    f.add_argument("--sha256", default=None, help="expected SHA-256 of the archive (default: $FEDGRASP_YCB_SHA256)")
    f.add_argument("--force", action="store_true", help="replace objects that are already installed")
    add_offline(parser, *sub.choices.values())
    return parser


def cmd_render(args) -> int:
    job = RenderJob(
        args.scenario,
        args.out,
        get_preset(args.preset),
        seed=args.seed,
        scenes=args.scenes,
        views=args.views,
        first_scene=args.first_scene,
        test_views=args.test_views,
        demos=not args.no_demos,
        renderer=args.renderer,
        workers=args.workers,
        ycb_root=args.ycb_root,
    )
    done = render_dataset(job)
    kept = f"{done.demos}/{done.objects} objects demonstrated" if job.demos else "no demonstrations"
    print(f"wrote {done.path}: {done.scenes} scenes x {done.views} views, {kept}", file=sys.stderr)
    return 0


def dataset_summary(path: Path) -> dict:
    reader = DatasetReader(path)
    try:
        info = reader.info
        summary = {k: info.get(k) for k in INFO_KEYS}
        summary["demo_kept_fraction"] = round(info["demos"] / info["objects"], 4) if info.get("objects") else None
        summary.update(
            {k: info[k] for k in ("first_scene", "test_views", "renderer", "schemas", "message_counts") if k in info}
        )
        return summary
    finally:
        reader.close()


def cmd_export(args) -> int:
    from shared.dataset.transforms_json import export_scene

    views = export_scene(args.path, args.scene, args.out)
    print(f"wrote {args.out}: scene {args.scene}, {views} views (transforms.json, images/, depths/)", file=sys.stderr)
    return 0


def cmd_info(args) -> int:
    print(json.dumps(dataset_summary(args.path), indent=2))
    return 0


def cmd_fetch(args) -> int:
    from scenarios.fetch import FetchError, fetch_ycb, ycb_source
    from scenarios.ycb import missing_note

    root = (args.root or default_ycb_root()).expanduser()
    url, sha256 = ycb_source(args.url, args.sha256)
    if offline():
        raise UserError(f"offline: not downloading {url}")
    try:
        installed = fetch_ycb(root, url, sha256=sha256, force=args.force)
    except FetchError as e:
        raise UserError(str(e)) from None
    total = len(list(root.glob("Ycb*/model.urdf")))
    note = missing_note(installed.missing)
    print(f"{root}: {len(installed.names)} objects installed, {total} present{note}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = {"render": cmd_render, "info": cmd_info, "export": cmd_export, "fetch-ycb": cmd_fetch}[args.command]
    return run_command("scenarios", lambda: command(args))


if __name__ == "__main__":
    sys.exit(main())
