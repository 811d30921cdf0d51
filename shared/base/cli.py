"""Helpers every fedgrasp command shares: argument types, one-line errors, the exit path."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from shared.base.errors import UserError
from shared.base.host_memory import keep_freed_memory
from shared.base.network import go_offline


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a usage mistake on one line (and exits 2)."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


class _Offline(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=False, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        go_offline()
        setattr(namespace, self.dest, True)


def add_offline(*parsers: argparse.ArgumentParser) -> None:
    """`--offline` on each parser (a program's and its subcommands'): never touch the network;
    set as soon as it is parsed, for this process and the ones it starts (`shared.base.network`)."""
    for p in parsers:
        p.add_argument(
            "--offline", action=_Offline, help="never use the network (also $FEDGRASP_OFFLINE=1 or $HF_HUB_OFFLINE=1)"
        )


def vit_weights_arg(text: str) -> Path | None:
    """`--vit-weights`: a timm ViT safetensors file, or a Hugging Face hub id (fetched into the hub
    cache unless offline; `shared.base.pretrained`); "none": random initialisation."""
    from shared.base.pretrained import resolve_vit_weights

    if text.strip().lower() == "none":
        return None
    try:
        return resolve_vit_weights(text)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--vit-weights: ")) from None


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    return _int_at_least(text, 0)


COMPILE_MODES = ("auto", "on", "off")


def add_compile(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """`--compile {auto,on,off}` (`shared.engine.compilation`)."""
    p.add_argument(
        "--compile",
        choices=COMPILE_MODES,
        default=default,
        help="torch.compile the policy's value step: on, off (eager) or auto (on for CUDA, off on CPU, "
        f"where it measured no faster; default: {default})",
    )


def workers_arg(text: str) -> int | str:
    """`--workers`: an integer >= 1, or `auto`."""
    if text == "auto":
        return text
    return _int_at_least(text, 1)


def add_workers(p: argparse.ArgumentParser) -> None:
    """`--workers N|auto` (`shared.evaluation.workers`)."""
    p.add_argument(
        "--workers",
        type=workers_arg,
        default="auto",
        metavar="N|auto",
        help="processes that play the simulated episodes, each on its share of the cores; the per-object "
        "outcomes are the same for any N (default: auto, one per usable core)",
    )


def port_number(text: str) -> int:
    """A TCP port: 1 to 65535."""
    value = positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 1 to 65535, got {value}")
    return value


def output_file(text: str) -> Path:
    """An output path whose folder exists (the file itself is written atomically later)."""
    path = Path(text)
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"folder {path.parent} does not exist")
    return path


def run_command(prog: str, func: Callable[[], int | None]) -> int:
    """Run a command body: user mistakes become one line on stderr and exit code 2."""
    logging.basicConfig(level=logging.WARNING, format=f"{prog}: %(levelname)s: %(message)s")
    keep_freed_memory()
    try:
        return int(func() or 0)
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
