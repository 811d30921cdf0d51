"""`fedgrasp`: local (pool) NeRF training, novel-view evaluation and the end-to-end demo
(grasp training, evaluation, tuning and the backbone comparison join as they land)."""

from __future__ import annotations

import sys

from shared.cli import ArgumentParser, run_command
from shared.commands import demo, eval_nerf, train_nerf

COMMANDS = (train_nerf, eval_nerf, demo)


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="fedgrasp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("fedgrasp", lambda: args.run(args))


if __name__ == "__main__":
    sys.exit(main())
