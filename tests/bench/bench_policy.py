"""Benchmark: the implicit grasp policy's throughput and FLOP/s, its encoder / value-step split, and
simulated grasp attempts per second.

Run with `make bench` (pytest -s, so the tables are printed). It measures and reports; it asserts only
that every measurement ran and gave finite numbers, never a timing threshold.

Part 1 (policy): the planning path of `shared.grasp.planning.plan_grasps`, in its two pieces:
`observation_value_fn` (the image features of the observation, computed once: the *encoder*) and
`shared.grasp.policy.optimise` (gradient ascent of the candidates, then one ranking pass: the *value
steps*). Inputs: one evaluation scene (prism-clutter, scene 0) observed from the three fixed source views at
the preset's image size (`open_scene(...).observe()` and `view_tensors`), a freshly initialised
`MVNeRF(preset.nerf)` (random weights: timing does not depend on them), and both grasp-model kinds the
evaluation uses on three views: a 1-view model (per-view values summed, thesis eq. 3.28) and a 3-view model.
tiny runs its preset policy as configured; small and paper run one batch of the preset's batch size for a
few steps (the table says how many of the preset's candidates and steps), because candidate-steps cost the
same whichever batch or step they belong to; the whole preset plan is then extrapolated from the measured
pieces (and marked so). Before the timed run one step's work (values + `torch.autograd.grad` to the
poses on one batch) and one ranking pass are counted with `FlopCounterMode`, which also warms up.

FLOP/s: FLOPs counted by `torch.utils.flop_counter.FlopCounterMode` (matmuls, convolutions and attention
only; elementwise work, grid_sample and gathers count zero) over the mean step time. Reference: a
`torch.matmul` of (M, W) @ (W, W), M = batch x 42 support poses x 3 views, W the field width, forward +
backward to the left operand (the frozen backbone's activations get gradients, its weights do not), counted
the same way, repeated to a bounded number of FLOPs, best of its repeats, in the same run.

Part 1a (compiled): one value step of the small preset's batch eager and under `--compile on` in this
process (compile time cold and from the cache as rows of their own), and the eager step in two child
processes with glibc's default allocator and with `shared.base.host_memory.keep_freed_memory`.

Part 2 (simulated attempts): `shared.evaluation.episode.run_episode` on the same test scenes at the tiny image
size (80x60, tiny renderer), with a trivial planner that always returns one fixed top-down pose and with
the real policy (`model_planner_factory`, tiny preset policy) on tiny 1-view and 3-view models. One
warm-up episode per planner on another scene is not counted.

Threads: chosen as in every bench (`benchkit.threads_fixture`: `$FEDGRASP_BENCH_THREADS`, else one per usable
core, 1 if the probe finds the cores busy); the probe is repeated before every group of rows, and each row
says how many threads it ran with.

Output: stdout, and `$FEDGRASP_BENCH_OUT/policy.md` (default: `bench-results/policy.md` in the repo).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import resource
import time
from pathlib import Path

import benchkit
import numpy as np
import torch
from benchkit import (
    best_of,
    counted,
    fresh_backbone,
    observe,
    recheck_threads,
    threads_row_note,
)

from shared.config.policy import load_policy_config
from shared.config.presets import get_preset
from shared.evaluation.episode import EpisodeConfig, PlannedGrasp, run_episode
from shared.evaluation.model_planner import model_planner_factory
from shared.geometry import Pose
from shared.geometry.workspace import Workspace
from shared.grasp.model import GraspValueModel, observation_value_fn
from shared.grasp.policy import PolicyStep, optimise
from shared.grasp.poses import uniform_poses
from shared.nerf.model import MVNeRF

SEED = 0
SUPPORT_POSES = 42
SOURCE_VIEWS = 3
SCENE = ("prism-clutter", 0)
# Part 1 per preset: (model view counts, candidates or None = the preset's, steps or None = the preset's,
# timed runs (best kept), encoder repeats). Every run is one batch of at most the preset's batch size.
POLICY_PLAN = {
    "tiny": ((1, 3), None, None, 3, 3),
    "small": ((1, 3), None, 2, 1, 2),  # one batch of the preset's 512
    "paper": ((3, 1), 2048, 2, 1, 1),
}
# Part 2: the counted episodes (scenario, scene index), and the warm-up episode's.
EPISODES = (("prism-simple", 0), ("prism-simple", 1), ("prism-clutter", 0), ("prism-clutter", 1))
WARM_EPISODE = ("prism-simple", 2)
FIXED_POSE = Pose(np.array([0.0, 0.0, 0.03]), np.array([1.0, 0.0, 0.0, 0.0]))  # top-down (+z down) at the centre


log = benchkit.logger("bench_policy")
matmul_rate = benchkit.MatmulReference(SEED).rate


# --- fixtures -----------------------------------------------------------------------------------
report = benchkit.report_fixture(
    "policy.md",
    "# Implicit grasp policy and simulated attempts (`tests/bench/bench_policy.py`)",
    ("machine", "value step", "profile", "policy", "split", "compiled", "pruning", "episodes", "notes"),
)
threads = benchkit.threads_fixture()


def grasp_model(backbone: MVNeRF, views: int) -> GraspValueModel:
    """A grasp model on a frozen backbone, as `load_grasp_model` leaves it (backbone frozen, readout in eval)."""
    return benchkit.grasp_model(backbone, views, "dgrasp", SEED + 1, readout_eval=True)


def model_label(views: int) -> str:
    return "1-view model, 3 views summed" if views == 1 else f"{views}-view model"


# --- part 0: the value step by hand against autograd, in processes of their own -------------------------
CHILD = Path(__file__).resolve().parent / "value_step_child.py"
PROFILE_ROWS = 10


def _child(*args: object) -> dict:
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(CHILD), *map(str, args)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.splitlines()[-1])


def _children(*runs: tuple) -> list[dict]:
    """The outputs of a child per argument tuple, one after another (each timed alone); a smoke run's
    (benchkit.SMOKE) all at once: it only shows that each still runs, and a child is mostly torch's import."""
    import json
    import subprocess
    import sys

    if not benchkit.SMOKE:
        return [_child(*args) for args in runs]
    argv = [[sys.executable, str(CHILD), *map(str, args)] for args in runs]
    procs = [subprocess.Popen(a, stdout=subprocess.PIPE, text=True) for a in argv]
    outs = [p.communicate()[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    return [json.loads(out.splitlines()[-1]) for out in outs]


def _plans_at_once(runs: list[tuple], sync: Path) -> tuple[float, list[dict]]:
    """Plans in child processes side by side, their timed plans started together once all are warm:
    (the longest child's seconds, their outputs)."""
    import json
    import subprocess
    import sys

    sync.mkdir(parents=True, exist_ok=True)
    args = [[sys.executable, str(CHILD), *map(str, a), str(sync), str(len(runs))] for a in runs]
    procs = [subprocess.Popen(a, stdout=subprocess.PIPE, text=True) for a in args]
    outs = [json.loads(p.communicate()[0].splitlines()[-1]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    return max(o["seconds"] for o in outs), outs


def _profile_table(label: str, step: dict) -> list[str]:
    total = step["profiled_s"] * 1e3
    ops = sorted((r for r in step["profile"] if r["name"].startswith("aten::")), key=lambda r: -r["self_ms"])
    lines = [f"{label}: {total:,.0f} ms per profiled step (the profiler's own cost included)", ""]
    lines += ["| operator | self ms per step | share of the step | calls per step |", "|---|---:|---:|---:|"]
    lines += [
        f"| `{r['name']}` | {r['self_ms']:,.1f} | {100 * r['self_ms'] / total:.1f}% | {r['calls']:,.0f} |"
        for r in ops[:PROFILE_ROWS]
    ]
    phases = [r for r in step["profile"] if r["name"].startswith("value: ")]
    if phases:  # the by-hand step's parts (record_function ranges in shared/grasp/value_gradient.py)
        lines += ["", "| part (by hand) | ms per step (self + children) |", "|---|---:|"]
        lines += [f"| {r['name'][7:]} | {r['total_ms']:,.1f} |" for r in phases]
    return [*lines, ""]


EARLY_POLICY = "small-dgrasp-1v-early"  # the named policy that skips work (README, "Policy work that can be skipped")


def _plan_runs(cores: int, by_hand: bool, plans: int, sync: Path, policy: str = "-") -> list[tuple]:
    """(processes, seconds, plans, threads each) of `plans` plans in one process on all cores, then in two
    processes at once on half each, with `policy` (`-`: the comparison's). A smoke run (benchkit.SMOKE) runs
    only the two at once: the same child code, its start-together sync too."""
    runs = []
    if not benchkit.SMOKE:
        one = _child("plans", cores, int(by_hand), plans, policy)
        runs.append(("1 process", one["seconds"], one["plans"], one["threads"]))
    wall, outs = _plans_at_once([("plans", max(1, cores // 2), int(by_hand), plans, policy)] * 2, sync)
    runs.append(("2 processes at once", wall, sum(o["plans"] for o in outs), outs[0]["threads"]))
    return runs


def _plan_rows(label: str, runs: list[tuple], before: float) -> list[str]:
    """The plans table's rows of one configuration; `before`: plans per hour of autograd in one process."""
    return [
        f"| {label} | {processes} | {per} | {count} | {seconds:.1f} | **{count * 3600 / seconds:,.0f}** | "
        f"{seconds / count:.2f} | **{count * 3600 / seconds / before:.2f}** |"
        for processes, seconds, count, per in runs
    ]


def test_value_step_by_hand_against_autograd(report, threads, tmp_path):
    """Before (autograd through the model, today's reference) and after (`PoseValue`), each measured
    in a fresh process with the allocator settings every command uses."""
    smoke = benchkit.SMOKE
    # a smoke run's children take the bench's own threads (tests/test_bench_smoke.py: 1): on cores busy with other
    # work, all of them spin-wait for a descheduled thread (the attempts child at tiny, 2 threads: 35 s of CPU; 1: ~4)
    cores = threads if smoke else benchkit.usable_cores()
    recheck_threads(report)
    steps = dict(zip((False, True), _children(*(("step", cores, int(by_hand)) for by_hand in (False, True)))))
    rows = []
    for by_hand, st in steps.items():
        rate = st["flops"] / st["best_s"]
        rows.append(
            f"| {'by hand' if by_hand else 'autograd (before)'} | {st['candidates']} | {1e3 * st['best_s']:,.0f} | "
            f"{1e3 * st['median_s']:,.0f} | **{steps[False]['best_s'] / st['best_s']:.2f}** | "
            f"{st['flops'] / st['candidates'] / 1e6:.1f} | {rate / 1e9:.1f} | {st['matmul_rate'] / 1e9:.1f} | "
            f"**{rate / st['matmul_rate']:.2f}** | {1e3 * st['matrix_products_s']:,.0f} | "
            f"{1e3 * st['irreducible_s']:,.0f} | **{steps[False]['best_s'] / st['irreducible_s']:.2f}** | {st['threads']} |"
        )
    plans_n, scenes = (1, 1) if smoke else (4, 5)
    runs = {}
    for by_hand in (True,) if smoke else (False, True):  # a smoke run only shows that each part still runs
        runs["by hand" if by_hand else "autograd (before)"] = _plan_runs(
            cores, by_hand, plans_n, tmp_path / str(by_hand)
        )
    runs[f"by hand, `{EARLY_POLICY}`"] = _plan_runs(cores, True, plans_n, tmp_path / "early", EARLY_POLICY)
    first = next(iter(runs.values()))[0]
    before = first[2] * 3600 / first[1]
    plan_rows = [row for label, r in runs.items() for row in _plan_rows(label, r, before)]
    attempt_rows = []
    for by_hand, workers in ((True, 2),) if smoke else ((False, 1), (True, 1), (True, 2)):
        a = _child("attempts", cores, int(by_hand), scenes, workers)
        attempt_rows.append(
            f"| {'by hand' if by_hand else 'autograd (before)'} | {workers} | {a['scenes']} | {a['attempts']} | "
            f"{a['seconds']:.1f} | **{a['seconds'] / a['attempts']:.2f}** |"
        )
    policy = "the preset's" if smoke else "`small-dgrasp-1v-pruned`, the comparison's"
    report["value step"] = [
        "## The value step by hand (`shared/grasp/value_gradient.py`) against autograd",
        "",
        f"One value step (values + gradients to the poses) of the preset's batch at `{'tiny' if smoke else 'small'}`, 1-view",
        "model on 3 views, random weights; best and median of 9 (3 rounds of 3, in turn with the floors below), each in a fresh process",
        "with `keep_freed_memory` (as every command). MFLOP and GFLOP/s counted as in the policy table; *of GEMM* =",
        "GFLOP/s over the same-shape matmul's (M = batch x 42 x 3, W = field width), measured in the same child.",
        "*Products alone*: the step's own matrix products (every `mm`, `addmm`, `bmm`, `baddbmm` it runs, backward",
        "included) replayed with nothing between them, same shapes and strides, best of 9. *+ exp, sin, samplers*: those",
        "and the step's ELUs, sines, cosines and bilinear samples (forward and backward) replayed the same way: work",
        "that no rewrite keeping the model's arithmetic removes, however fused. *Ceiling*: autograd's best over that",
        "floor, the most such a rewrite of the step could gain.",
        "",
        "| value step | candidates | best ms | median ms | speed-up (best) | MFLOP per candidate | GFLOP/s | "
        "same-shape matmul GFLOP/s | of GEMM | products alone ms | + exp, sin, samplers ms | ceiling | threads |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"Plans with {policy} policy on the same observation, {plans_n} per process after one warm-up plan: one",
        f"process on all {cores} cores, or two processes at once on half each (what `--workers 2` runs). *plans/h* counts",
        "every process's plans over the wall time (two processes: the longer one's, timed plans started together once",
        "both were warm); *s per plan* is machine time (wall / plans); *x before*: plans/h over the first row's.",
        f"The last rows run `{EARLY_POLICY}` instead, the named policy chosen on held-out scenes to skip work.",
        "",
        "| value step | processes | threads each | plans | wall s | plans/h | machine s per plan | x before |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *plan_rows,
        "",
        f"A small evaluation: {scenes} prism-simple scenes of a held-out seed stream (5000, verification: not test,",
        f"tuning, probe or diagnosis), {policy} policy on a random-weight model, scene build, rendering and physics included.",
        "",
        "| value step | workers | scenes | attempts | wall s | s per attempt |",
        "|---|---:|---:|---:|---:|---:|",
        *attempt_rows,
        "",
    ]
    report["profile"] = [
        "## Profile of one value step (`torch.profiler`, by operator)",
        "",
        *_profile_table("autograd (before)", steps[False]),
        *_profile_table("by hand", steps[True]),
    ]
    assert all(
        st["best_s"] > 0 and st["flops"] > 0 and st["irreducible_s"] > 0 and st["matrix_products_s"] > 0
        for st in steps.values()
    )


# --- part 1: the policy -----------------------------------------------------------------------------
@dataclasses.dataclass
class PolicyRun:
    ascent: float  # seconds from the start of `optimise` to its last step's end
    total: float  # the whole `optimise` call (ascent + ranking pass + sort)
    step_times: list[float]


def timed_optimise(value_fn, box: Workspace, cfg) -> PolicyRun:
    stamps: list[float] = []
    t0 = time.perf_counter()
    ranked = optimise(
        value_fn,
        box,
        cfg,
        generator=torch.Generator().manual_seed(SEED),
        on_step=lambda _: stamps.append(time.perf_counter()),
    )
    total = time.perf_counter() - t0
    assert len(ranked) == cfg.candidates and torch.isfinite(ranked.values).all()
    assert len(stamps) == cfg.steps
    edges = [t0, *stamps]
    return PolicyRun(stamps[-1] - t0 if stamps else 0.0, total, [b - a for a, b in zip(edges, edges[1:])])


def test_policy_throughput(report, threads):
    box = Workspace()
    rows, split_rows = [], []
    for name, (view_counts, candidates, steps, runs, encoder_repeats) in benchkit.presets(POLICY_PLAN).items():
        preset = get_preset(name)
        full, width = preset.policy, preset.nerf.field.width
        cfg = dataclasses.replace(full, candidates=candidates or full.candidates, steps=steps or full.steps)
        cfg = dataclasses.replace(cfg, batch=min(full.batch, cfg.candidates))
        assert cfg.candidates <= cfg.batch, "the plan measures one batch"
        obs = observe(name, SCENE, SEED)
        images, K, cfw = obs["images"], obs["K"], obs["camera_from_world"]
        backbone = fresh_backbone(name, SEED)
        encoder_s = encoder_flops = None
        for views in view_counts:
            recheck_threads(report)
            model = grasp_model(backbone, views)

            def encode():
                with torch.no_grad():
                    return observation_value_fn(model, images, K, cfw)

            if encoder_s is None:  # the same images through the same encoder for both model kinds
                log(f"policy: {name}, encoder on {SOURCE_VIEWS} views of {images.shape[-1]}x{images.shape[-2]}")
                _, encoder_flops = counted(encode)
                encoder_s = best_of(encode, encoder_repeats, warm=False)
            value_fn = encode()

            pos0, quat0 = uniform_poses(cfg.batch, box, torch.Generator().manual_seed(SEED + 2))

            def step_work():
                p, q = pos0.clone().requires_grad_(True), quat0.clone().requires_grad_(True)
                return torch.autograd.grad(value_fn(p, q).sum(), (p, q))

            def ranking_work():
                with torch.no_grad():
                    return value_fn(pos0, quat0)

            log(
                f"policy: {name}, {model_label(views)}: counting one step and one ranking pass on {cfg.batch} candidates"
            )
            _, step_flops = counted(step_work)
            _, rank_flops = counted(ranking_work)
            log(
                f"policy: {name}, {model_label(views)}: {runs} timed run(s) of {cfg.candidates} candidates x {cfg.steps} steps"
            )
            run = min((timed_optimise(value_fn, box, cfg) for _ in range(runs)), key=lambda r: r.ascent)
            step_s = run.ascent / cfg.steps
            ranking_s = run.total - run.ascent
            throughput = cfg.candidates * cfg.steps / run.ascent
            rate = step_flops / step_s
            ref = matmul_rate(cfg.batch * SUPPORT_POSES * SOURCE_VIEWS, width)
            reduced = cfg.candidates != full.candidates or cfg.steps != full.steps
            run_label = (
                f"{cfg.candidates} x {cfg.steps} (preset {full.candidates} x {full.steps}, batch {full.batch})"
                if reduced
                else f"{cfg.candidates} x {cfg.steps} (the preset's)"
            )
            rows.append(
                f"| {name} | {model_label(views)} | {run_label} | {cfg.batch} | {1e3 * step_s:,.0f} "
                f"({1e3 * min(run.step_times):,.0f}) | **{throughput:,.0f}** | {step_flops / cfg.batch / 1e6:.0f} | "
                f"{rate / 1e9:.1f} | {ref / 1e9:.1f} | **{rate / ref:.2f}** | "
                f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.1f} | {torch.get_num_threads()} |"
            )
            # The whole preset plan: the encoder once, every candidate-step at the measured rate, the ranking
            # pass of every candidate at the measured rate (identical to the measurement when not reduced).
            full_steps_s = full.candidates * full.steps / throughput
            full_rank_s = full.candidates * ranking_s / cfg.candidates
            plan_s = encoder_s + full_steps_s + full_rank_s
            run_plan_s = encoder_s + run.total
            split_rows.append(
                f"| {name} | {model_label(views)} | {1e3 * encoder_s:,.0f} ({encoder_flops / 1e9:.1f} GFLOP) | "
                f"{cfg.candidates} x {cfg.steps}: {run.ascent:.2f} | {ranking_s:.2f} ({rank_flops / cfg.batch / 1e6:.0f} "
                f"MFLOP/cand.) | {100 * encoder_s / run_plan_s:.1f}% | {full.candidates} x {full.steps} | "
                f"{plan_s:,.1f} | **{100 * encoder_s / plan_s:.2f}%** | {'extrapolated' if reduced else 'measured'} | "
                f"{torch.get_num_threads()} |"
            )
            assert run.ascent > 0 and step_flops > 0 and math.isfinite(throughput)
    report["policy"] = [
        "## Policy throughput and FLOP/s",
        "",
        "`optimise` on the value function of one observation (three source views of prism-clutter scene 0 at the preset's",
        "image size), the preset's policy settings (two Adams with decays, quaternion renormalised, position clamped).",
        "*candidates x steps*: what ran (a reduced run is one batch of the preset's batch size for a few steps).",
        "*ms/step*: mean over the run's steps (best step in brackets), each step = values + gradients to the poses of the",
        "whole batch, then the two Adam steps. *candidate-steps/s* = candidates x steps / ascent time (ranking pass",
        "excluded). MFLOP per candidate-step counted with FlopCounterMode on one step's work; GFLOP/s over the mean step.",
        "Reference: (M, W) @ (W, W) forward + backward to the left operand, M = batch x 42 x 3 views. *peak RSS*: this",
        "process's peak resident memory so far (all rows before included).",
        "",
        "| preset | model | candidates x steps | batch | ms/step (best) | candidate-steps/s | MFLOP per candidate-step "
        "| GFLOP/s | matmul GFLOP/s | ratio | peak RSS GiB | threads |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
    ]
    report["split"] = [
        "## Time split: encoder (once per observation) and value steps",
        "",
        "*encoder*: `observation_value_fn` (the backbone's image features of the three views; best of its repeats after a",
        "counted warm-up). *value steps*: the ascent of the run above; *ranking*: `optimise`'s final no-grad pass over the",
        "candidates and the sort. *encoder share (run)* = encoder / (encoder + the whole `optimise` call). *full preset plan*:",
        "encoder + preset candidates x steps at the measured candidate-steps/s + the ranking pass of every candidate at the",
        "measured rate: *extrapolated* where the run was reduced, the measured run itself otherwise.",
        "",
        "| preset | model | encoder ms | value steps s | ranking s | encoder share (run) | full preset plan | plan s "
        "| encoder share (plan) | plan s is | threads |",
        "|---|---|---:|---|---|---:|---|---:|---:|---|---:|",
        *split_rows,
        "",
    ]


# --- part 1a: compiled against eager, and glibc's freed blocks kept ---------------------------------
# One value step (values + gradients to the poses) of the small preset's batch on a 1-view model, 3 views
# summed: eager, then `--compile on` (shared.engine.compilation) in the same process; compile time cold (a fresh
# cache folder) and from the cache (dynamo reset, the same folder). Then the eager step in two child
# processes, glibc's default allocator against `shared.base.host_memory.keep_freed_memory`, side by side.
COMPILED_PRESET, COMPILED_STEPS = "small", 5
ALLOCATOR_CHILD = """
import sys, time, torch
sys.path[:0] = [{bench!r}, {repo!r}]
from shared.base.host_memory import keep_freed_memory
if sys.argv[1] == "kept":
    assert keep_freed_memory()
import benchkit
from shared.geometry.workspace import Workspace
from shared.grasp.model import observation_value_fn
from shared.grasp.poses import uniform_poses
torch.set_num_threads({threads})
obs = benchkit.observe({preset!r}, {scene!r}, 0)
model = benchkit.grasp_model(benchkit.fresh_backbone({preset!r}, 0), 1, "dgrasp", 1, readout_eval=True)
with torch.no_grad():
    fn = observation_value_fn(model, obs["images"], obs["K"], obs["camera_from_world"])
pos0, quat0 = uniform_poses({batch}, Workspace(), torch.Generator().manual_seed(2))
def step():
    p, q = pos0.clone().requires_grad_(True), quat0.clone().requires_grad_(True)
    return torch.autograd.grad(fn(p, q).sum(), (p, q))
step()
times = []
for _ in range({steps}):
    t = time.perf_counter(); step(); times.append(time.perf_counter() - t)
print(min(times), sorted(times)[len(times) // 2])
"""


def _step_seconds(value_fn, pos0, quat0, steps: int) -> tuple[float, float]:
    """(best, median) seconds of one value step after a warm-up step."""

    def step():
        p, q = pos0.clone().requires_grad_(True), quat0.clone().requires_grad_(True)
        return torch.autograd.grad(value_fn(p, q).sum(), (p, q))

    step()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    return min(times), sorted(times)[len(times) // 2]


@benchkit.not_in_smoke
def test_compiled_value_step(report, threads, tmp_path, monkeypatch):
    import subprocess
    import sys
    from pathlib import Path

    from shared.engine import compilation

    preset = get_preset(COMPILED_PRESET)
    batch = preset.policy.batch
    obs = observe(COMPILED_PRESET, SCENE, SEED)
    pos0, quat0 = uniform_poses(batch, Workspace(), torch.Generator().manual_seed(SEED + 2))
    rows = []
    recheck_threads(report)
    eager_fn = observation_value_fn(
        grasp_model(fresh_backbone(COMPILED_PRESET, SEED), 1), obs["images"], obs["K"], obs["camera_from_world"]
    )
    eager = _step_seconds(eager_fn, pos0, quat0, COMPILED_STEPS)
    rows.append(f"| eager | {1e3 * eager[0]:,.0f} | {1e3 * eager[1]:,.0f} | 1.00 | | | {torch.get_num_threads()} |")
    lacking = compilation.missing_toolchain()
    if lacking is None:
        monkeypatch.setenv(compilation.INDUCTOR_CACHE_ENV, str(tmp_path / "inductor"))
        compile_s = []
        for _ in ("cold", "cached"):
            torch._dynamo.reset()
            fn = observation_value_fn(
                grasp_model(fresh_backbone(COMPILED_PRESET, SEED), 1),
                obs["images"],
                obs["K"],
                obs["camera_from_world"],
                compile=True,
            )
            p, q = pos0.clone().requires_grad_(True), quat0.clone().requires_grad_(True)
            t = time.perf_counter()
            torch.autograd.grad(fn(p, q).sum(), (p, q))
            compile_s.append(time.perf_counter() - t)
        fast = _step_seconds(fn, pos0, quat0, COMPILED_STEPS)
        torch._dynamo.reset()
        rows.append(
            f"| --compile on | {1e3 * fast[0]:,.0f} | {1e3 * fast[1]:,.0f} | **{eager[0] / fast[0]:.2f}** | "
            f"{compile_s[0]:.0f} | {compile_s[1]:.0f} | {torch.get_num_threads()} |"
        )
    else:
        rows.append(f"| --compile on | not run: {lacking} | | | | | |")
    here = Path(__file__).resolve().parent
    child = ALLOCATOR_CHILD.format(
        bench=str(here),
        repo=str(here.parents[1]),
        threads=torch.get_num_threads(),
        preset=COMPILED_PRESET,
        scene=SCENE,
        batch=batch,
        steps=COMPILED_STEPS,
    )
    allocator = {}
    for kind in ("default", "kept"):
        out = subprocess.run([sys.executable, "-c", child, kind], capture_output=True, text=True, check=True)
        allocator[kind] = [float(x) for x in out.stdout.split()[-2:]]
    d, k = allocator["default"], allocator["kept"]
    rows.append(
        f"| eager, child process, glibc's default allocator | {1e3 * d[0]:,.0f} | {1e3 * d[1]:,.0f} | | | | {torch.get_num_threads()} |"
    )
    rows.append(
        f"| eager, child process, freed blocks kept (every command) | {1e3 * k[0]:,.0f} | {1e3 * k[1]:,.0f} | "
        f"**{d[0] / k[0]:.2f}** vs default | | | {torch.get_num_threads()} |"
    )
    assert eager[0] > 0 and all(v > 0 for v in d + k)
    report["compiled"] = [
        "## The value step compiled against eager; glibc's freed blocks kept",
        "",
        f"One value step (values + gradients to the poses) of {batch} candidates at `{COMPILED_PRESET}`, 1-view model, 3 views",
        f"summed; best and median of {COMPILED_STEPS} after a warm-up. *compile s*: the first call of the compiled step,",
        "cold (an empty cache folder) and from the cache (dynamo reset, the same folder). The last two rows run the eager",
        "step in child processes, with glibc's default allocator and with `shared.base.host_memory.keep_freed_memory` (which every",
        "command calls); the rows above run in this process, whose allocator is glibc's default.",
        "",
        "| step | best ms | median ms | speed-up (best) | compile s (cold) | compile s (cached) | threads |",
        "|---|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
    ]


# --- part 1b: candidate pruning ---------------------------------------------------------------------
# Per preset: candidates (None: the preset's) for the thesis's 1v dGrasp policy (table 4.2) and the same
# with pruning (mvnerf-dgrasp-1v-pruned), timed on a 1-view model, 3 views summed. paper: counted only.
PRUNE_PLAN = {"tiny": None, "small": 500, "paper": None}
PRUNE_TIMED = ("tiny", "small")


def counted_plan(value_fn, cfg) -> tuple[int, float, float]:
    """(candidate-steps, seconds, best value) of one `optimise` call."""
    steps: list[int] = []

    def count(s: PolicyStep) -> None:
        steps.append(s.positions.shape[0])

    start = time.perf_counter()
    ranked = optimise(value_fn, Workspace(), cfg, generator=torch.Generator().manual_seed(SEED), on_step=count)
    return sum(steps), time.perf_counter() - start, float(ranked.values[0])


def cheap_value(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """A smooth analytic value: the candidate counts of a plan do not depend on the value function."""
    return -(p**2).sum(-1) + q[:, 3] ** 2


def test_candidate_pruning(report, threads):
    rows = []
    for name, candidates in benchkit.presets(PRUNE_PLAN).items():
        preset = get_preset(name)
        base = dataclasses.replace(preset.policy, candidates=candidates or preset.policy.candidates)
        base = dataclasses.replace(base, batch=min(base.batch, base.candidates))
        if name in PRUNE_TIMED:
            recheck_threads(report)
            obs = observe(name, SCENE, SEED)
            model = grasp_model(fresh_backbone(name, SEED), 1)
            with torch.no_grad():
                value_fn = observation_value_fn(model, obs["images"], obs["K"], obs["camera_from_world"])
        else:
            value_fn = cheap_value
        results = {}
        for policy in ("mvnerf-dgrasp-1v", "mvnerf-dgrasp-1v-pruned"):
            cfg = load_policy_config(policy, base)
            log(f"pruning: {name}, {policy}, {cfg.candidates} candidates x {cfg.steps} steps")
            results[policy] = (cfg, *counted_plan(value_fn, cfg))
        (cfg, full_steps, full_s, full_best), (_, pruned_steps, pruned_s, pruned_best) = results.values()
        timed = name in PRUNE_TIMED
        assert 0 < pruned_steps < full_steps
        rows.append(
            f"| {name} | {cfg.candidates} x {cfg.steps} | {full_steps:,} | {pruned_steps:,} | "
            f"**{pruned_steps / full_steps:.2f}** | "
            + (f"{full_s:.2f} | {pruned_s:.2f} | **{pruned_s / full_s:.2f}** | {full_best:.3f} / {pruned_best:.3f} |"
               if timed else "counted only (analytic value) | | | |")
            + f" {torch.get_num_threads()} |"
        )  # fmt: skip
    report["pruning"] = [
        "## Candidate pruning (successive halving, beyond the thesis)",
        "",
        "The thesis's 1v dGrasp policy (table 4.2 row `mvnerf-dgrasp-1v`) against the same with pruning",
        "(`mvnerf-dgrasp-1v-pruned`: after every 4th step the best half go on, at least 16), same seed and candidates,",
        "on a randomly initialised 1-view model with the three views summed (timing does not depend on the weights; the",
        "success of the two on trained models is in the issue's closing note). *candidate-steps*: the candidates each step",
        "ran, summed (from `optimise`'s on_step). paper: counted on an analytic value only (a paper plan on these cores is",
        "minutes per run); the counts do not depend on the value function.",
        "",
        "| preset | candidates x steps | candidate-steps (thesis) | candidate-steps (pruned) | ratio | plan s (thesis) "
        "| plan s (pruned) | time ratio | best value thesis / pruned | threads |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---:|",
        *rows,
        "",
    ]


# --- part 2: simulated attempts ----------------------------------------------------------------------
def fixed_planner(views) -> PlannedGrasp:
    assert len(views) == SOURCE_VIEWS
    return PlannedGrasp(FIXED_POSE)


def test_simulated_attempts(report, threads):
    tiny = get_preset("tiny")
    width, height = tiny.render.width, tiny.render.height
    backbone = fresh_backbone("tiny", SEED)
    planners = {"fixed top-down pose (no model)": lambda seed: fixed_planner}
    for views in (1, 3):
        planners[f"policy, tiny {model_label(views)}"] = model_planner_factory(
            grasp_model(backbone, views), tiny.policy
        )
    rows, base = [], None
    episodes = EPISODES[:1] if benchkit.SMOKE else EPISODES
    for label, factory in planners.items():
        recheck_threads(report)
        log(f"episodes: {label}: 1 warm-up episode + {len(episodes)} counted")
        run_episode(EpisodeConfig(*WARM_EPISODE, seed=SEED, width=width, height=height), factory(SEED))
        attempts, wall = 0, 0.0
        parts = dict(build=0.0, render=0.0, planner=0.0, simulation=0.0)
        stages: collections.Counter[str] = collections.Counter()
        lifted = 0
        for k, (scenario, index) in enumerate(episodes):
            t = time.perf_counter()
            result = run_episode(
                EpisodeConfig(scenario, index, seed=SEED, width=width, height=height), factory(SEED + k)
            )
            wall += time.perf_counter() - t
            attempts += len(result.attempts)
            lifted += sum(a.attempt.lifted for a in result.attempts)
            stages.update(result.stages)
            tm = result.timings
            for key, value in (
                ("build", tm.build_seconds),
                ("render", tm.render_seconds),
                ("planner", tm.planner_seconds),
                ("simulation", tm.simulation_seconds),
            ):
                parts[key] += value
        assert attempts > 0 and wall > 0
        rate = attempts / wall
        base = base or rate
        ms = " / ".join(f"{1e3 * parts[k] / attempts:.1f}" for k in ("build", "render", "planner", "simulation"))
        outcome = ", ".join(f"{s} {n}" for s, n in stages.most_common())
        rows.append(
            f"| {label} | {len(episodes)} | {attempts} | {lifted} | {wall:.2f} | **{rate:.2f}** | "
            f"{rate / base:.3f} | {ms} | {outcome} | {torch.get_num_threads()} |"
        )
    scenes = ", ".join(f"{s} {i}" for s, i in episodes)
    report["episodes"] = [
        "## Simulated grasp attempts per second (`run_episode`)",
        "",
        f"Test scenes {scenes} (grasp-evaluation seed stream, seed {SEED}) at {width}x{height}, tiny renderer; each",
        "episode renders the three source views before every attempt, plans, executes with `execute_grasp`, removes a",
        "lifted object and lets the rest settle, for up to 2n attempts. The policy planners run the tiny preset policy",
        f"({tiny.policy.candidates} candidates x {tiny.policy.steps} steps, encoder included) on randomly initialised tiny "
        "models, so their grasps are arbitrary; the fixed planner's pose is top-down at the workspace centre, 3 cm up.",
        "*attempts/s* = attempts / wall time of the episodes (scene build included); *x fixed* = over the fixed planner's.",
        "",
        "| planner | episodes | attempts | lifted | wall s | attempts/s | x fixed | ms per attempt: build / render / "
        "planner / simulation | outcome stages | threads |",
        "|---|---:|---:|---:|---:|---:|---:|---|---|---:|",
        *rows,
        "",
    ]
    report["notes"] = [
        "## Notes",
        "",
        *report.get("late_notes", []),
        threads_row_note(),
        "- Backbones and readouts are randomly initialised: the cost does not depend on the weights.",
        "- FlopCounterMode counts matmuls, convolutions and attention (forward and backward); grid_sample, the "
        "encodings, gathers, Adam and elementwise work count zero, so the achieved FLOP/s is what the matmul work",
        "  gets per second of the whole step.",
        "- Reduced runs (small, paper) keep one batch at the preset's batch size, so the per-candidate-step cost is",
        "  the preset's; the preset's later steps cost the same as its first (same shapes), so the full plan scales linearly.",
    ]
