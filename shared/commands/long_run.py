"""`fedgrasp long-run`: a study run inside the repository, committed as it goes (`make small`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.base.cli import positive_int
from shared.base.processes import python_module


def add_parser(sub) -> None:
    p = sub.add_parser(
        "long-run",
        help="run a fedgrasp command (a study) and commit its run directory every --every seconds and at "
        "each stage's end",
        description="For runs longer than a stretch of work: the run directory lives in this git repository "
        "(e.g. docs/results/small/comparison); only it is committed (never anything else), with a message "
        "naming the stage and its progress; a commit that meets another git command's lock is skipped, not "
        "waited for. Its .gitignore keeps out what regenerates (datasets: their scenes' hashes are kept). "
        "Example: fedgrasp long-run --run-dir D -- compare --preset small --run-dir D --resume",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="the run directory, inside a git work tree")
    p.add_argument("--every", type=positive_int, default=900, help="seconds between commits (default: 900)")
    p.add_argument(
        "--checkpoint-every",
        type=positive_int,
        default=1800,
        help="an in-progress checkpoint is committed only when it replaces one at least this many seconds "
        "older (default: 1800)",
    )
    p.add_argument("--label", default=None, help="how its commit messages start (default: the run directory)")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the fedgrasp command to run")
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.studies.repository_run import CommitLoop, git, write_gitignore

    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        raise UserError("long-run: give the fedgrasp command to run after --")
    run_dir = args.run_dir.resolve()
    # the run directory need not exist yet, nor its parents: its nearest folder that does says which work tree
    nearest = next(p for p in (run_dir, *run_dir.parents) if p.is_dir())
    top = git(nearest, "rev-parse", "--show-toplevel", check=False)
    if top.returncode != 0:
        raise UserError(f"long-run: {args.run_dir} is not inside a git work tree")
    repo = Path(top.stdout.strip())
    write_gitignore(run_dir)
    loop = CommitLoop(repo, run_dir, args.label or str(run_dir.relative_to(repo)), args.every, args.checkpoint_every)
    print(
        f"long-run: fedgrasp {' '.join(command)}; committing {run_dir.relative_to(repo)} every {args.every} s",
        file=sys.stderr,
    )
    return loop.run([*python_module("shared.commands"), *command])
