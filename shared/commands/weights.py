"""`fedgrasp weights`: which pretrained weights are on this machine, and fetching the missing ones."""

from __future__ import annotations

import sys

from shared.base.pretrained import KNOWN


def add_parser(sub) -> None:
    p = sub.add_parser(
        "weights",
        help="list the pretrained weights (ViT, LPIPS's AlexNet, CLIP) and fetch the missing ones",
        description="List each pretrained model the thesis uses, whether it is on this machine and where, and "
        "download those that are missing (the ViT and CLIP into the Hugging Face cache, AlexNet into the torch hub "
        "cache). With --list or --offline nothing is downloaded.",
    )
    p.add_argument("names", nargs="*", metavar="NAME", help=f"only these: {', '.join(KNOWN)} (default: all)")
    p.add_argument("--list", action="store_true", help="only list; download nothing")
    p.set_defaults(run=run)


def run(args) -> int:
    from shared.base.errors import UserError
    from shared.base.network import offline
    from shared.base.pretrained import cached, fetch, source_text

    unknown = [n for n in args.names if n not in KNOWN]
    if unknown:
        raise UserError(f"unknown weights {', '.join(unknown)}; valid: {', '.join(KNOWN)}")
    failed = []
    for name in args.names or list(KNOWN):
        weights = KNOWN[name]
        path = cached(weights)
        if path is None and not (args.list or offline()):
            try:
                path = fetch(weights)
            except UserError as e:
                failed.append(name)
                print(f"weights: {name}: {e}", file=sys.stderr)
        state = f"present  {path}" if path else f"missing  (from {source_text(weights)})"
        print(f"{name:14s} {state}\n{'':14s} {weights.what}")
    if failed:
        raise UserError(f"could not fetch {', '.join(failed)} (reasons above)")
    return 0
