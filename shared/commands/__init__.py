"""`fedgrasp`: local (pool) NeRF training, novel-view evaluation, grasp-value training and
landscapes, simulated grasp evaluation, policy tuning, planning from your own images, the
thesis's experiments as studies, and the end-to-end demo."""

from __future__ import annotations

import signal
import sys
import threading

from shared.base.cli import ArgumentParser, add_offline, run_command
from shared.commands import (
    compare,
    demo,
    diagnose,
    eval_grasp,
    eval_nerf,
    landscape,
    long_run,
    membership,
    plan,
    scale_check,
    study,
    train_grasp,
    train_nerf,
    tune,
    weights,
)

COMMANDS = (
    train_nerf,
    eval_nerf,
    train_grasp,
    landscape,
    eval_grasp,
    diagnose,
    tune,
    plan,
    membership,
    study,
    compare,
    long_run,
    scale_check,
    demo,
    weights,
)


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="fedgrasp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    for module in COMMANDS:
        module.add_parser(sub)
    add_offline(parser, *sub.choices.values())
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if argv is None and threading.current_thread() is threading.main_thread():
        # run as the program: `finally` blocks run on SIGTERM too, so a study stops the server and
        # clients it started (not when called with arguments, e.g. by the tests' own process)
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    return run_command("fedgrasp", lambda: args.run(args))


if __name__ == "__main__":
    sys.exit(main())
