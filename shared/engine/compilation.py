"""`--compile {auto,on,off}`: torch.compile (inductor) for the policy's value step, one cache,
eager when it cannot run.

- `off` (the default): eager, the code as it runs without this module (bit for bit).
- `on`: compile; where no C++ compiler (or no Python headers) is found, or the device is neither
  CPU nor CUDA, or compilation itself fails, the function runs eager and the program says so
  once (a log line, never a traceback, never a silent difference).
- `auto`: `on` on CUDA, `off` on CPU. On the CPUs this project was measured on (2 cores, AVX-512,
  torch 2.13) the compiled value step did not pay: 0.55x of eager at `small` as shipped (`make
  bench`, policy.md "compiled"), 0.83x to 1.26x for other cuts of the same function, after 111 to
  145 s of cold compilation per graph (14 to 24 s from the cache); the bench measures it again on
  the machine at hand. `on` still compiles on CPU for whoever measures otherwise.

Inductor's caches (generated kernels, compiled graphs) live in one stable folder,
`$FEDGRASP_CACHE/inductor` or `~/.cache/fedgrasp/inductor`, so a second process, a site
worker's next round or the next evaluation loads what an earlier one compiled instead of
compiling again. Shapes that vary (the pruned candidate batches of the policy: 512, 256, ...)
use torch.compile's automatic dynamic shapes: the first size compiles static, the first
different size recompiles once with a symbolic batch, which then serves every later size.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import sysconfig
from collections.abc import Callable
from pathlib import Path
from typing import Literal, TypeVar

import torch

CompileMode = Literal["auto", "on", "off"]  # shared.base.cli.COMPILE_MODES, the flag's choices
CACHE_ENV = "FEDGRASP_CACHE"
INDUCTOR_CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # where inductor looks (torch._inductor.runtime.cache_dir_utils)
DEFAULT_CXX = (
    "g++"  # what inductor's CPU backend runs on Linux unless $CXX names another (torch._inductor.config.cpp.cxx)
)

log = logging.getLogger("fedgrasp.compile")
F = TypeVar("F", bound=Callable)


def cache_dir() -> Path:
    """The stable folder of inductor's caches."""
    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "fedgrasp") / "inductor"


def missing_toolchain() -> str | None:
    """What inductor's CPU backend lacks on this machine (None: nothing): a C++ compiler or Python.h."""
    cxx = os.environ.get("CXX")
    if shutil.which(cxx or DEFAULT_CXX) is None:
        return f"no C++ compiler ({cxx!r} from $CXX not found)" if cxx else "no C++ compiler (g++; or name one in $CXX)"
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not headers.is_file():
        return f"no Python headers ({headers} is missing; e.g. the python3-dev package)"
    return None


@functools.cache
def _say_once(message: str) -> None:
    log.warning(message)


def resolve(mode: CompileMode, device: torch.device | str) -> bool:
    """Whether to compile under `mode` on `device`; `on` that cannot compile says why, once."""
    kind = torch.device(device).type
    if mode == "off" or (mode == "auto" and kind != "cuda"):
        return False
    lacking = missing_toolchain() if kind == "cpu" else None
    if kind not in ("cpu", "cuda"):
        lacking = f"the device is {kind}, and only CPU and CUDA are compiled"
    if lacking is None:
        return True
    if mode == "on":
        _say_once(f"--compile on: running eager: {lacking}")
    return False


def use_cache_dir() -> Path:
    """Point inductor at `cache_dir()` unless the user chose another folder with
    $TORCHINDUCTOR_CACHE_DIR; child processes inherit it. Inductor writes its own default
    (/tmp/torchinductor_$USER, lost at reboot) into that variable the first time it asks, so
    that value counts as not chosen."""
    current = os.environ.get(INDUCTOR_CACHE_ENV)
    if current is None or os.path.abspath(current) == os.path.abspath(_inductor_default()):
        os.environ[INDUCTOR_CACHE_ENV] = str(cache_dir())
    folder = Path(os.environ[INDUCTOR_CACHE_ENV])
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _inductor_default() -> str:
    """The folder inductor uses when nobody chose one (its own rule, where this torch has it)."""
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:  # older torch: the same rule, /tmp/torchinductor_<user>
        import getpass
        import tempfile

        return os.path.join(tempfile.gettempdir(), f"torchinductor_{getpass.getuser()}")
    return default_cache_dir()


def compiled(fn: F, name: str) -> F:
    """`fn` under torch.compile (inductor, automatic dynamic shapes), falling back to `fn` itself
    (with one log line naming `name` and the reason) if compiling it fails.

    The first call also differentiates the result once (when it carries a gradient) inside the
    same guard, so a backward that aot_autograd compiles lazily fails here, not later in the
    caller's `autograd.grad`. Any exception of the compiled call falls back: a genuine error of
    `fn` then comes again from the eager call, with its own message."""
    use_cache_dir()
    fast = torch.compile(fn)
    state = {"eager": False, "checked": False}

    @functools.wraps(fn)
    def run(*args, **kwargs):
        if state["eager"]:
            return fn(*args, **kwargs)
        try:
            out = fast(*args, **kwargs)
            if not state["checked"]:
                _backward_once(out, args)
                state["checked"] = True
            return out
        except Exception as e:
            state["eager"] = True
            _say_once(f"compiling {name} failed, running it eager: {str(e).strip().splitlines()[0][:200]}")
            return fn(*args, **kwargs)

    return run  # type: ignore[return-value]


def _backward_once(out, args) -> None:
    leaves = [a for a in args if isinstance(a, torch.Tensor) and a.requires_grad]
    if isinstance(out, torch.Tensor) and out.requires_grad and leaves:
        torch.autograd.grad(out.sum(), leaves, retain_graph=True, allow_unused=True)
