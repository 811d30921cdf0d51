"""Helpers shared by the benchmarks in this folder (`make bench`): the report each module writes, the
torch thread choice with its busy-cores probe, best-of timing, FLOP counting, the reference matmul and
the fresh random models and observations the benches time.

Not a benchmark itself (`make bench` collects only `bench_*.py`). The bench modules import it as a
sibling module: there is no `__init__.py` in tests/ or tests/bench/, so pytest's default (prepend)
import mode puts this folder on sys.path before it imports a bench module.

Fixtures are made per bench module by the factories (`report_fixture`, `threads_fixture`), so each
module keeps its own title, section order and module-scoped state:

    report = benchkit.report_fixture("nerf.md", "# ... (`tests/bench/bench_nerf.py`)", ("machine", ...))
    threads = benchkit.threads_fixture()
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from shared.config.presets import get_preset
from shared.evaluation.episode import EpisodeConfig, open_scene
from shared.grasp.model import GraspValueModel
from shared.nerf.data import view_tensors
from shared.nerf.model import MVNeRF

REPO = Path(__file__).resolve().parents[2]
CONTENDED_FACTOR = 4.0  # probe: N-thread elementwise op this much slower than 1-thread -> cores are busy
# A smoke run: every bench once at tiny (tests/test_bench_smoke.py; `make test-fast` runs all but the
# federation bench's): no timing is asserted, it only shows that each still runs; sections that exist only
# beyond tiny are skipped
SMOKE = os.environ.get("FEDGRASP_BENCH_SMOKE") == "1"
# the reference matmul is repeated to about this many FLOPs per timing (at least once); a smoke run's reference
# only has to run (at the tiny value step's shape 2e9 FLOPs are ~1,000 calls: 8 s a rate on a busy core)
REF_FLOPS = 2e7 if SMOKE else 2e9
REF_REPEATS = 1 if SMOKE else 7  # best of this many timings of the reference (each ~10-50 ms), after one warm-up
not_in_smoke = pytest.mark.skipif(SMOKE, reason="beyond tiny only (smoke run)")
LATE_NOTE_ROWS = "the rows from there on use 1 thread (*threads* column)"


def logger(name: str) -> Callable[[str], None]:
    """A progress logger to stderr, each line tagged `[name]` (pytest -s shows it as it happens)."""

    def log(message: str) -> None:
        print(f"[{name}] {message}", file=sys.stderr, flush=True)

    return log


def presets(plan: dict) -> dict:
    """A bench's per-preset plan, only its tiny entry in a smoke run."""
    return {k: v for k, v in plan.items() if k == "tiny"} if SMOKE else plan


def best_of(run: Callable[[], object], repeats: int = 3, warm: bool = True) -> float:
    """Best wall seconds of `repeats` calls of `run`, after one untimed warm-up call unless `warm` is False
    (allocations, oneDNN primitive creation)."""
    if warm:
        run()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t)
    return best


# --- the machine ----------------------------------------------------------------------------------
def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def cpu_model() -> str:
    cpu = "unknown CPU"
    with contextlib.suppress(OSError):
        cpu = next(
            (
                line.split(":", 1)[1].strip()
                for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")
            ),
            cpu,
        )
    return cpu


def load_average() -> str:
    """The 1/5/15-minute load averages, formatted, or "n/a"."""
    return ", ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


# --- the report -----------------------------------------------------------------------------------
def report_fixture(file_name: str, title: str, order: Iterable[str], initial: dict[str, list[str]] | None = None):
    """A module-scoped `report` fixture: a dict of sections (lists of lines) that the tests fill; when the
    module ends, the sections named in `order` are printed under `title` and written to
    `$FEDGRASP_BENCH_OUT/<file_name>` (default: bench-results/ in the repo). `initial`: sections to start with."""
    order = tuple(order)

    @pytest.fixture(scope="module")
    def report():
        """Sections of the report, filled by the tests; printed and written when the module ends."""
        sections: dict[str, list[str]] = {name: list(lines) for name, lines in (initial or {}).items()}
        yield sections
        text = "\n".join([title, ""] + [line for name in order for line in sections.get(name, [])])
        out_dir = Path(os.environ.get("FEDGRASP_BENCH_OUT") or REPO / "bench-results")
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / file_name
        path.write_text(text + "\n")
        print("\n" + text + f"\n(written to {path})\n", flush=True)

    return report


# --- threads --------------------------------------------------------------------------------------
def elementwise_probe(threads: int, n: int = 1 << 16, repeats: int = 30) -> float:
    """Best seconds of exp() over n floats with `threads` torch threads (parallel above 32k elements)."""
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        x = torch.randn(n)
        return best_of(lambda: torch.exp(x), repeats)
    finally:
        torch.set_num_threads(saved)


def threads_fixture(probe_in_reason: bool = True, details: Callable[[], str] | None = None):
    """A module-scoped `threads` fixture (needs the module's `report`): sets torch's thread count for the
    module (restored afterwards) and writes the report's "machine" section.

    Threads: `$FEDGRASP_BENCH_THREADS` if set, else one per usable core, unless the elementwise probe finds
    the cores busy with other processes (an N-thread op more than CONTENDED_FACTOR x slower than the 1-thread
    one: OpenMP's fork/join then waits for a descheduled thread on every parallel op), then 1 thread.
    `probe_in_reason`: the one-per-core reason quotes the probe's timings too. `details`: called after the
    choice, its text is appended to the threads line. The probe's (1-thread s, N-thread s, usable cores)
    are kept in `report["threads_probe"]` (not printed)."""

    @pytest.fixture(scope="module")
    def threads(report) -> int:
        """Set torch's thread count for the module (restored afterwards) and describe the machine."""
        saved = torch.get_num_threads()
        usable = usable_cores()
        one, many = elementwise_probe(1), elementwise_probe(usable)
        probe = f"exp over 64k floats {1e6 * many:.0f} us with {usable} threads vs {1e6 * one:.0f} us with 1"
        forced = os.environ.get("FEDGRASP_BENCH_THREADS")
        if forced:
            chosen, why = int(forced), "set by $FEDGRASP_BENCH_THREADS"
        elif usable > 1 and many > CONTENDED_FACTOR * one:
            chosen, why = 1, f"fell back from {usable}: the probe found the cores busy with other processes ({probe})"
        else:
            chosen, why = usable, "one per usable core" + (f" (probe: {probe})" if probe_in_reason else "")
        torch.set_num_threads(chosen)
        cpu, load = cpu_model(), load_average()
        report["machine"] = [
            "## Machine",
            "",
            f"- CPU: {cpu}; cores: {os.cpu_count()} ({usable} usable by this process); "
            f"torch CPU capability: {torch.backends.cpu.get_cpu_capability()}",
            f"- load average at start (1/5/15 min): {load}",
            f"- Python {platform.python_version()}, torch {torch.__version__}",
            f"- **torch threads: {chosen}** ({why})" + (details() if details else ""),
            "",
        ]
        report["threads_probe"] = [one, many, usable]
        yield chosen
        torch.set_num_threads(saved)

    return threads


def recheck_threads(report, after: str = LATE_NOTE_ROWS) -> None:
    """Drop to 1 thread if the cores became busy since the choice (unless the thread count was forced);
    says so in `report["late_notes"]`, ending with `after` (what the drop applies to)."""
    current = torch.get_num_threads()
    if current == 1 or os.environ.get("FEDGRASP_BENCH_THREADS"):
        return
    one, many = elementwise_probe(1), elementwise_probe(current)
    if many > CONTENDED_FACTOR * one:
        torch.set_num_threads(1)
        report.setdefault("late_notes", []).append(
            f"- The cores became busy during the run (exp over 64k floats {1e6 * many:.0f} us with {current} threads vs "
            f"{1e6 * one:.0f} us with 1): {after}."
        )


def threads_row_note() -> str:
    """The notes line of benches whose rows carry a *threads* column (load average read now, at the end)."""
    return (
        f"- *threads*: the torch threads a row ran with (in this process); wall clock on a possibly shared "
        f"machine (load average at the end: {load_average()})."
    )


# --- FLOP counting --------------------------------------------------------------------------------
class _GlobalScope:
    """Stands in for FlopCounterMode's per-module tracker: everything is counted under "Global" only.

    The tracker's module hooks break `torch.autograd.grad` calls on graphs whose leaves are inputs
    ("A leaf node was passed to _will_engine_execute_node ..."), which the jacobian path makes; only
    the total is needed here."""

    parents = frozenset({"Global"})

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def counted(run: Callable[[], object]) -> tuple[object, int]:
    """(result, FLOPs) of one call of `run` (matmuls, convolutions, attention; forward and backward)."""
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _GlobalScope()
    with counter:
        out = run()
    return out, counter.get_total_flops()


class MatmulReference:
    """The reference rate: FLOP/s of (rows, width) @ (width, width), forward (no grad) or forward + backward to
    the left operand, counted with `counted`, repeated to about `ref_flops`, best of `repeats` after a warm-up.

    Each rate is measured once per (rows, width, backward, torch threads) and kept; make one instance per
    bench module, so each module's reference comes from its own run."""

    def __init__(self, seed: int, ref_flops: float = REF_FLOPS, repeats: int = REF_REPEATS):
        self.seed, self.ref_flops, self.repeats = seed, ref_flops, repeats
        self._rates: dict[tuple[int, int, bool, int], float] = {}

    def rate(self, rows: int, width: int, backward: bool = True) -> float:
        key = (rows, width, backward, torch.get_num_threads())
        if key not in self._rates:
            g = torch.Generator().manual_seed(self.seed)
            a = torch.randn(rows, width, generator=g).requires_grad_(backward)
            b = torch.randn(width, width, generator=g)
            out = None if backward else torch.empty(rows, width)
            ones = torch.ones(rows, width)

            def once():
                if backward:
                    torch.autograd.grad(a @ b, a, ones)
                else:
                    with torch.no_grad():
                        torch.matmul(a, b, out=out)

            _, flops = counted(once)
            repeats = max(1, round(self.ref_flops / flops))

            def run():
                for _ in range(repeats):
                    once()

            self._rates[key] = repeats * flops / best_of(run, self.repeats)
        return self._rates[key]


# --- models and observations ----------------------------------------------------------------------
def fresh_backbone(name: str, seed: int) -> MVNeRF:
    """A freshly initialised `MVNeRF` of the preset (random weights: timing does not depend on them)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MVNeRF(get_preset(name).nerf)


def grasp_model(backbone: MVNeRF, views: int, variant: str, seed: int, readout_eval: bool = False) -> GraspValueModel:
    """A grasp model on the shared frozen backbone; the readout starts from the same weights (`seed`) every time.
    `readout_eval`: the readout in eval mode too, as `load_grasp_model` leaves it."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GraspValueModel.create(backbone, views, variant)
    model.freeze_backbone()
    if readout_eval:
        model.readout.eval()
    return model


def observe(name: str, scene: tuple[str, int], seed: int) -> dict[str, torch.Tensor]:
    """The three fixed source views of one evaluation scene (scenario, index) at the preset's image size, as tensors."""
    r = get_preset(name).render
    episode_scene = open_scene(EpisodeConfig(scene[0], scene[1], seed=seed, width=r.width, height=r.height))
    try:
        return view_tensors(episode_scene.observe())
    finally:
        episode_scene.close()
