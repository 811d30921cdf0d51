"""One measurement of `bench_policy.py`'s value-step section, in a process of its own (run by the bench).

Each configuration gets a fresh process with the allocator settings every command uses
(`keep_freed_memory`) and its own torch thread count, so autograd and by-hand rows, and one against
two concurrent processes, are measured alike. Prints one JSON object on stdout.

    python value_step_child.py step    THREADS BY_HAND   -> ms per value step, FLOPs, profile rows
    python value_step_child.py plans   THREADS BY_HAND N POLICY [DIR K] -> seconds of N plans with the named policy
                                   (`-`: the comparison's), started once K processes are warm (each leaves a file in DIR)
    python value_step_child.py attempts THREADS BY_HAND SCENES WORKERS -> a small evaluation's seconds and attempts
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[2])]

from shared.base.host_memory import keep_freed_memory  # noqa: E402

keep_freed_memory()

import benchkit  # noqa: E402
import torch  # noqa: E402

from shared.config.policy import load_policy_config  # noqa: E402
from shared.config.presets import get_preset  # noqa: E402
from shared.evaluation import seed_streams  # noqa: E402
from shared.geometry.workspace import Workspace  # noqa: E402
from shared.grasp.model import observation_value_fn  # noqa: E402
from shared.grasp.policy import optimise  # noqa: E402
from shared.grasp.poses import uniform_poses  # noqa: E402

SMOKE = os.environ.get("FEDGRASP_BENCH_SMOKE") == "1"  # `make test-fast`: tiny, once, to see it still runs
PRESET = "tiny" if SMOKE else "small"
POLICY = None if SMOKE else "small-dgrasp-1v-pruned"  # the comparison's policy (shared/config/compare.py)
SCENE = ("prism-clutter", 0)
HELD_OUT_SEED = seed_streams.VERIFICATION  # timing only: not the test, tuning, probe or diagnosis scenes
TIMED = (1, 1) if SMOKE else (3, 3)  # (runs in a row, rounds) of `best_alternating`: 9 timed runs of each
PROFILED = 1 if SMOKE else 3


def _model():
    return benchkit.grasp_model(benchkit.fresh_backbone(PRESET, 0), 1, "dgrasp", 1, readout_eval=True)


def _value_fn(model, by_hand: bool):
    obs = benchkit.observe(PRESET, SCENE, 0)
    with torch.no_grad():
        return observation_value_fn(model, obs["images"], obs["K"], obs["camera_from_world"], by_hand=by_hand)


def _policy(name: str | None = POLICY):
    base = get_preset(PRESET).policy
    return base if name is None else load_policy_config(name, base)


MATRIX_PRODUCTS = ("mm", "addmm", "addmm_", "bmm", "baddbmm")
# work that no rewrite keeping the model's arithmetic removes: the ELUs' exponentials, the encodings' sines and
# cosines, the bilinear samples and their gradient (fused or not, each element is computed once)
TRANSCENDENTAL = ("elu", "elu_", "sin", "cos", "grid_sampler_2d", "grid_sampler_2d_backward")


def replays_of(one, subsets: dict[str, tuple[str, ...]]) -> dict:
    """For each subset of ATen op names, a function that runs those of the ops one call of `one` runs (autograd's
    backward included), alone: the same ops on random operands of the same shapes and strides, nothing between
    them (`one` is recorded once). A rewrite that keeps this work cannot make the step faster: a floor, not a target."""
    from torch.utils._python_dispatch import TorchDispatchMode

    names = {n for subset in subsets.values() for n in subset}
    calls = []

    def spec(a):
        if isinstance(a, torch.Tensor):
            return ("tensor", tuple(a.shape), a.stride(), a.dtype)
        return ("value", a)

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func.overloadpacket.__name__ in names:
                calls.append((func, [spec(a) for a in args], {k: spec(v) for k, v in kwargs.items()}))
            return func(*args, **kwargs)

    with Record():
        one()
    g = torch.Generator().manual_seed(3)
    made: dict[tuple, torch.Tensor] = {}

    def operand(s):
        """One buffer per (shape, strides, dtype), shared by every call that reads or writes one: the step's
        chunks meet their operands in cache, and a replay over distinct buffers would time memory instead."""
        if s[0] == "value":
            return s[1]
        if s not in made:
            shape, stride, dtype = s[1:]
            size = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True)) if all(shape) else 1
            if dtype == torch.bool:
                made[s] = torch.ones(size, dtype=dtype).as_strided(shape, stride)
            else:  # in [-0.5, 0.5): sample positions inside the image
                made[s] = torch.rand(size, generator=g).sub_(0.5).as_strided(shape, stride)
        return made[s]

    replay = [(f, [operand(a) for a in args], {k: operand(v) for k, v in kw.items()}) for f, args, kw in calls]

    def only(subset: tuple[str, ...]):
        chosen = [call for call in replay if call[0].overloadpacket.__name__ in subset]

        def ops():
            for f, args, kw in chosen:
                f(*args, **kw)

        return ops

    return {label: only(subset) for label, subset in subsets.items()}


def best_alternating(runs: dict, repeats: int, rounds: int = 3) -> dict:
    """Sorted seconds of each function, run `repeats` times in a row, in turn with the others, `rounds` times: on
    a machine whose speed drifts from minute to minute each round times all of them within seconds, so their
    ratios hold, and each function still meets its own warm caches on the runs after its first."""
    times: dict = {k: [] for k in runs}
    for _ in range(rounds):
        for k, run in runs.items():
            run()
            for _ in range(repeats):
                t = time.perf_counter()
                run()
                times[k].append(time.perf_counter() - t)
    return {k: sorted(v) for k, v in times.items()}


def step(by_hand: bool) -> dict:
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    fn = _value_fn(_model(), by_hand)
    batch = get_preset(PRESET).policy.batch
    pos0, quat0 = uniform_poses(batch, Workspace(), torch.Generator().manual_seed(2))

    def one():
        p, q = pos0.clone().requires_grad_(True), quat0.clone().requires_grad_(True)
        return torch.autograd.grad(fn(p, q).sum(), (p, q))

    with FlopCounterMode(display=False) as counter:
        one()
    one()
    floors = replays_of(one, {"products": MATRIX_PRODUCTS, "irreducible": MATRIX_PRODUCTS + TRANSCENDENTAL})
    timed = best_alternating({"step": one, **floors}, *TIMED)
    times = timed["step"]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t = time.perf_counter()
        for _ in range(PROFILED):
            one()
        profiled = (time.perf_counter() - t) / PROFILED
    rows = [
        {
            "name": e.key,
            "self_ms": e.self_cpu_time_total / 1e3 / PROFILED,
            "total_ms": e.cpu_time_total / 1e3 / PROFILED,
            "calls": e.count / PROFILED,
        }
        for e in prof.key_averages()
    ]
    return {
        "candidates": batch,
        "best_s": times[0],
        "median_s": sorted(times)[len(times) // 2],
        "flops": counter.get_total_flops(),
        "matrix_products_s": timed["products"][0],
        "irreducible_s": timed["irreducible"][0],
        "profiled_s": profiled,
        "profile": rows,
        "matmul_rate": benchkit.MatmulReference(0).rate(batch * 42 * 3, get_preset(PRESET).nerf.field.width),
    }


def plans(by_hand: bool, n: int, policy: str | None, sync: Path | None, together: int) -> dict:
    """n plans with `policy` (None: the comparison's) after a warm-up one; with `sync`, the timed plans start
    once `together` processes are warm."""
    model = _model()
    cfg = _policy(policy if policy and not SMOKE else POLICY)
    optimise(_value_fn(model, by_hand), Workspace(), cfg, generator=torch.Generator().manual_seed(0))
    if sync is not None:
        (sync / f"ready-{os.getpid()}").touch()
        while len(list(sync.glob("ready-*"))) < together:
            time.sleep(0.01)
    t = time.perf_counter()
    for seed in range(1, n + 1):
        optimise(_value_fn(model, by_hand), Workspace(), cfg, generator=torch.Generator().manual_seed(seed))
    return {"plans": n, "seconds": time.perf_counter() - t}


def attempts(by_hand: bool, scenes: int, workers: int) -> dict:
    import shared.grasp.model as grasp_model
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.model_planner import model_planner_factory

    if not by_hand:  # the planner's value without the by-hand step: today's autograd path
        real = grasp_model.observation_value_fn

        def autograd_value_fn(*args, **kwargs):
            return real(*args, **{**kwargs, "by_hand": False})

        grasp_model.observation_value_fn = autograd_value_fn  # type: ignore[assignment]
        import shared.grasp.planning as planning

        planning.observation_value_fn = autograd_value_fn  # type: ignore[assignment]
    p = get_preset(PRESET)
    cfg = _policy()
    factory = model_planner_factory(_model(), cfg)
    t = time.perf_counter()
    result = evaluate_scenarios(
        ["prism-simple"],
        scenes,
        1,
        factory,
        HELD_OUT_SEED,
        width=p.render.width,
        height=p.render.height,
        progress=False,
        workers=workers,
    )
    return {"seconds": time.perf_counter() - t, "attempts": result["mean"]["attempts"], "scenes": scenes}


if __name__ == "__main__":
    mode, threads, by_hand = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
    torch.set_num_threads(threads)
    if mode == "step":
        out = step(by_hand)
    elif mode == "plans":
        sync = Path(sys.argv[6]) if len(sys.argv) > 6 else None
        policy = None if sys.argv[5] == "-" else sys.argv[5]
        out = plans(by_hand, int(sys.argv[4]), policy, sync, int(sys.argv[7]) if sync else 1)
    else:
        out = attempts(by_hand, int(sys.argv[4]), int(sys.argv[5]))
    print(json.dumps({**out, "threads": torch.get_num_threads()}))
