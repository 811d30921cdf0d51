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

CompileMode = Literal["auto", "on", "off"]  # shared.cli.COMPILE_MODES, the flag's choices
CACHE_ENV = "FEDGRASP_CACHE"
INDUCTOR_CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # where inductor looks (torch._inductor.runtime.cache_dir_utils)
COMPILERS = ("g++", "c++", "clang++")  # inductor's CPU backend builds C++; $CXX first when set

log = logging.getLogger("fedgrasp.compile")
F = TypeVar("F", bound=Callable)


def cache_dir() -> Path:
    """The stable folder of inductor's caches."""
    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "fedgrasp") / "inductor"


def missing_toolchain() -> str | None:
    """What inductor's CPU backend lacks on this machine (None: nothing): a C++ compiler or Python.h."""
    cxx = os.environ.get("CXX")
    found = shutil.which(cxx) if cxx else next((c for c in COMPILERS if shutil.which(c)), None)
    if found is None:
        return f"no C++ compiler ({cxx!r} from $CXX not found)" if cxx else "no C++ compiler (g++, c++ or clang++)"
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
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    current = os.environ.get(INDUCTOR_CACHE_ENV)
    if current is None or os.path.abspath(current) == os.path.abspath(default_cache_dir()):
        os.environ[INDUCTOR_CACHE_ENV] = str(cache_dir())
    folder = Path(os.environ[INDUCTOR_CACHE_ENV])
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def compiled(fn: F, name: str) -> F:
    """`fn` under torch.compile (inductor, automatic dynamic shapes), falling back to `fn` itself
    (with one log line naming `name` and the reason) if compiling it fails."""
    import torch._dynamo.exc
    import torch._inductor.exc

    use_cache_dir()
    fast = torch.compile(fn)
    state = {"eager": False}

    @functools.wraps(fn)
    def run(*args, **kwargs):
        if state["eager"]:
            return fn(*args, **kwargs)
        try:
            return fast(*args, **kwargs)
        except (torch._dynamo.exc.BackendCompilerFailed, torch._inductor.exc.InductorError, OSError) as e:
            state["eager"] = True
            _say_once(f"compiling {name} failed, running it eager: {str(e).strip().splitlines()[0][:200]}")
            return fn(*args, **kwargs)

    return run  # type: ignore[return-value]
