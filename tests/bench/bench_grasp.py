"""Benchmark: the grasp value model's readout training step and its grasp-value evaluations, with FLOP/s.

Run with `make bench` (pytest -s, so the tables are printed). It measures and reports; it asserts only
that every measurement ran and gave finite numbers, never a timing threshold.

Inputs: for each preset one evaluation scene (prism-clutter, scene 0) is built and observed from the three
fixed source views (`shared.evaluation.episode.open_scene(...).observe()`, 0.8 m from the workspace centre,
looking at it) at the preset's image size; `view_tensors` turns them into images, K and camera_from_world.
The backbone is a freshly initialised `MVNeRF(preset.nerf)` (random weights: timing does not depend on them).

Part 1 (training steps): `shared.grasp.train.training_step` on a batch of the preset's grasp batch size
(the observation's first V views for every element; a top-down demonstration grasp near the workspace centre
with a random yaw and its straight 10 cm approach as the trajectory window), for the frozen-backbone variants
`grasp` (pose loss only) and `dgrasp` (pose + trajectory loss) with `pose_gradient` "naive" (create_graph
through the frozen backbone, then the double backward) and "jacobian" (J = dE/da by forward mode, then only
the readout twice). Each variant has its own readout (same initial weights) and Adam; one warm-up step each
(counted with `FlopCounterMode`, which also pays forward AD's one-off set-up), then the timed steps with the
variants interleaved (the order rotates every round), so the ratios to pose-only come from the same minutes.

Part 2 (evaluations): Q(o, a) for a batch of candidate poses uniform in the workspace, 1-view models on one
view and 3-view models on three, image features encoded once beforehand (not timed): forward only (no grad,
as in the policy's final ranking) and forward + backward to the poses (`torch.autograd.grad` of the summed
values w.r.t. position and quaternion, as in each policy step). What-if rows chunk the candidates
(`model.values(..., chunk=...)`), which the planning path does not do.

FLOP/s: FLOPs counted by `torch.utils.flop_counter.FlopCounterMode` on one call (matmuls, convolutions and
attention only; elementwise work, grid_sample and gathers count zero), over the best time. Reference: a
`torch.matmul` of (M, W) @ (W, W) with M = candidates x 42 support poses x views (for training: the pose
loss's candidates, batch x (1 + negatives)) and W the field width, counted the same way, forward only or
forward + backward to the left operand (the frozen backbone's weights get no gradient, its activations
do), repeated to a bounded number of FLOPs, best of its repeats, in the same run.

Threads: chosen as in every bench (`benchkit.threads_fixture`: `$FEDGRASP_BENCH_THREADS`, else one per usable
core, 1 if the probe finds the cores busy); the probe is repeated before every group of rows, and each row
says how many threads it ran with.

Output: stdout, and `$FEDGRASP_BENCH_OUT/grasp.md` (default: `bench-results/grasp.md` in the repo).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time

import benchkit
import pytest
import torch
from benchkit import (
    best_of,
    counted,
    fresh_backbone,
    grasp_model,
    observe,
    recheck_threads,
    threads_row_note,
)

from shared.config.presets import get_preset
from shared.geometry.workspace import Workspace
from shared.grasp.model import GraspValueModel
from shared.grasp.poses import axis_angle_to_quat, quat_multiply, uniform_poses
from shared.grasp.train import make_optimizer, training_step

SEED = 0
SUPPORT_POSES = 42
SCENE = ("prism-clutter", 0)
# Part 1 per preset: (views, warm-up steps, timed rounds); every round times one step of each variant
# (a smoke run, benchkit.SMOKE: one round at tiny).
TRAIN_PLAN = benchkit.presets({"tiny": ((1, 3), 1, 1 if benchkit.SMOKE else 4), "small": ((1, 3), 1, 2)})
VARIANTS = (("grasp", "-"), ("dgrasp", "naive"), ("dgrasp", "jacobian"))  # (variant, pose_gradient)
# Part 2: candidates per evaluation, views, the what-if chunk (candidates per field call), repeats.
EVAL_PRESETS = tuple(benchkit.presets({"tiny": None, "small": None}))
EVAL_CANDIDATES = 32 if benchkit.SMOKE else 1024
EVAL_VIEWS = (1, 3)
WHAT_IF_CHUNK = 16 if benchkit.SMOKE else 64  # below the candidates, so the what-if rows do chunk
REPEATS = 1 if benchkit.SMOKE else 3  # best of this many after one warm-up


log = benchkit.logger("bench_grasp")
matmul_rate = benchkit.MatmulReference(SEED).rate


# --- fixtures -----------------------------------------------------------------------------------
report = benchkit.report_fixture(
    "grasp.md",
    "# Grasp value model: training step and evaluations (`tests/bench/bench_grasp.py`)",
    ("machine", "train", "eval", "notes"),
)
threads = benchkit.threads_fixture()


@pytest.fixture(scope="module")
def observations(threads) -> dict[str, dict[str, torch.Tensor]]:
    """Per preset: the three source views of one evaluation scene at the preset's image size."""
    return {name: observe(name, SCENE, SEED) for name in sorted(set(TRAIN_PLAN) | set(EVAL_PRESETS))}


# --- part 1: training steps -----------------------------------------------------------------------
def demonstration_batch(obs: dict[str, torch.Tensor], views: int, batch: int) -> dict[str, torch.Tensor]:
    """A training batch: the observation's first `views` views per element, and one demonstration each:
    a top-down grasp (gripper +z pointing down) 3 cm above the table near the centre, random yaw, reached
    by a straight 10 cm descent sampled at 7 poses (window = the first 6, window_next = the last 6)."""
    g = torch.Generator().manual_seed(SEED)
    xy = (torch.rand(batch, 2, generator=g) - 0.5) * 0.2
    position = torch.cat([xy, torch.full((batch, 1), 0.03)], 1)
    down = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(batch, 4)  # 180 deg about x
    yaw = torch.zeros(batch, 3)
    yaw[:, 2] = (torch.rand(batch, generator=g) - 0.5) * 2 * math.pi
    quat = quat_multiply(axis_angle_to_quat(yaw), down)
    lift = torch.linspace(0.10, 0.0, 7)  # height above the grasp along the approach
    traj = torch.cat(
        [position[:, None] + lift[None, :, None] * torch.tensor([0.0, 0.0, 1.0]), quat[:, None].expand(batch, 7, 4)], -1
    )  # (B, 7, 7)
    return {
        "images": obs["images"][:views][None].repeat(batch, 1, 1, 1, 1),
        "K": obs["K"][:views][None].repeat(batch, 1, 1, 1),
        "camera_from_world": obs["camera_from_world"][:views][None].repeat(batch, 1, 1, 1),
        "grasp": torch.cat([position, quat], 1),
        "window": traj[:, :6].contiguous(),
        "window_next": traj[:, 1:].contiguous(),
    }


@dataclasses.dataclass
class StepVariant:
    label: tuple[str, str]
    model: GraspValueModel
    optimizer: torch.optim.Optimizer
    cfg: object
    generator: torch.Generator
    flops: int = 0
    times: list[float] = dataclasses.field(default_factory=list)

    def step(self, batch) -> dict[str, float]:
        stats = training_step(self.model, self.optimizer, batch, self.cfg, self.generator, torch.device("cpu"))
        assert math.isfinite(stats["loss"]), f"{self.label}: loss {stats['loss']}"
        return stats


def test_training_step(report, threads, observations):
    rows = []
    for name, (view_counts, warm, rounds) in TRAIN_PLAN.items():
        preset = get_preset(name)
        gcfg, width = preset.grasp, preset.nerf.field.width
        backbone = fresh_backbone(name, SEED)
        for views in view_counts:
            recheck_threads(report)
            batch = demonstration_batch(observations[name], views, gcfg.batch_size)
            runs = []
            for variant, gradient in VARIANTS:
                cfg = gcfg if gradient == "-" else dataclasses.replace(gcfg, pose_gradient=gradient)
                model = grasp_model(backbone, views, variant, SEED + 1)
                runs.append(
                    StepVariant(
                        (variant, gradient), model, make_optimizer(model, cfg), cfg, torch.Generator().manual_seed(SEED)
                    )
                )
            for run in runs:  # warm-up, counted
                log(f"training: {name}, {views} view(s), {run.label[0]} {run.label[1]}: {warm} warm-up step(s)")
                _, run.flops = counted(lambda: run.step(batch))
                for _ in range(warm - 1):
                    run.step(batch)
            log(f"training: {name}, {views} view(s): {rounds} timed round(s) of {len(runs)} variants")
            for r in range(rounds):
                for run in runs[r % len(runs) :] + runs[: r % len(runs)]:
                    t = time.perf_counter()
                    run.step(batch)
                    run.times.append(time.perf_counter() - t)
            with torch.no_grad():
                encode_s = best_of(
                    lambda: backbone.encode(batch["images"], batch["K"], batch["camera_from_world"]), REPEATS
                )
            pose_rows = gcfg.batch_size * (1 + gcfg.negatives) * SUPPORT_POSES * views
            ref = matmul_rate(pose_rows, width, backward=True)
            base = min(runs[0].times)
            traj = f"{gcfg.batch_size} x 6 x {gcfg.perturbations}"
            for run in runs:
                best, median = min(run.times), statistics.median(run.times)
                rate = run.flops / best
                trajectory = "-" if run.label[0] == "grasp" else traj
                rows.append(
                    f"| {name} | {views} | {gcfg.batch_size} x {1 + gcfg.negatives} | {trajectory} | {run.label[0]} | "
                    f"{run.label[1]} | {len(run.times)} | {best:.3f} | {median:.3f} | **{best / base:.2f}** | "
                    f"{1e3 * encode_s:.0f} | {run.flops / 1e9:.1f} | {rate / 1e9:.1f} | {ref / 1e9:.1f} | {rate / ref:.2f} | "
                    f"{torch.get_num_threads()} |"
                )
                assert best > 0 and run.flops > 0
    report["train"] = [
        "## Readout training step: pose loss only against pose + trajectory loss",
        "",
        "`training_step` on one batch (frozen random backbone, readout + Adam). *pose-loss poses* = batch x (demonstration +",
        "negatives); *trajectory samples* = batch x window of 6 demonstration poses x perturbations (dGrasp only). The step",
        "includes encoding the batch's images (no grad; *encode ms*, timed alone). *s/step*: best and median of the timed steps",
        "(variants interleaved, after a counted warm-up step each). *x pose-only* = best s/step over the pose-only variant's",
        "best in the same rows: the price of the trajectory loss's double backward (naive: create_graph through the backbone;",
        "jacobian: forward-mode J, then the readout twice). GFLOP/step counted with FlopCounterMode; the reference is",
        "(M, W) @ (W, W) forward + backward to the left operand with M = the pose loss's poses x 42 x views.",
        "",
        "| preset | views | pose-loss poses | trajectory samples | variant | pose_gradient | timed steps | s/step best | "
        "s/step median | x pose-only | encode ms | GFLOP/step | GFLOP/s | matmul GFLOP/s | ratio | threads |",
        "|---|---:|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
    ]


# --- part 2: grasp-value evaluations ----------------------------------------------------------------
def test_value_evaluations(report, threads, observations):
    rows = []
    box = Workspace()
    for name in EVAL_PRESETS:
        width = get_preset(name).nerf.field.width
        backbone = fresh_backbone(name, SEED)
        obs = observations[name]
        for views in EVAL_VIEWS:
            recheck_threads(report)
            model = grasp_model(backbone, views, "dgrasp", SEED + 1)
            model.readout.eval()
            with torch.no_grad():
                sources = model.encode(
                    obs["images"][None, :views], obs["K"][None, :views], obs["camera_from_world"][None, :views]
                )
            pos, quat = uniform_poses(EVAL_CANDIDATES, box, torch.Generator().manual_seed(SEED))
            pos, quat = pos[None], quat[None]
            rows_m = EVAL_CANDIDATES * SUPPORT_POSES * views

            def forward(chunk=None):
                with torch.no_grad():
                    values = model.values(sources, pos, quat, chunk)
                assert torch.isfinite(values).all()
                return values

            def forward_backward(chunk=None):
                p, q = pos.clone().requires_grad_(True), quat.clone().requires_grad_(True)
                values = model.values(sources, p, q, chunk)
                gp, gq = torch.autograd.grad(values.sum(), (p, q))
                assert torch.isfinite(gp).all() and torch.isfinite(gq).all()
                return gp

            cases = [
                ("forward (no grad)", "-", forward, False),
                ("forward + backward to the poses", "-", forward_backward, True),
                (
                    "forward + backward to the poses",
                    f"what-if: {WHAT_IF_CHUNK}",
                    lambda: forward_backward(WHAT_IF_CHUNK),
                    True,
                ),
            ]
            for mode, chunk, run, backward in cases:
                log(f"evaluations: {name}, {views} view(s), {EVAL_CANDIDATES} candidates, {mode}, chunk {chunk}")
                _, flops = counted(run)  # doubles as the warm-up
                seconds = best_of(run, REPEATS, warm=False)
                rate, ref = flops / seconds, matmul_rate(rows_m, width, backward)
                rows.append(
                    f"| {name} | {views} | {EVAL_CANDIDATES} | {mode} | {chunk} | {1e3 * seconds:.0f} | "
                    f"**{EVAL_CANDIDATES / seconds:,.0f}** | {flops / 1e9 / EVAL_CANDIDATES * 1e3:.1f} | "
                    f"{rate / 1e9:.1f} | {ref / 1e9:.1f} | **{rate / ref:.2f}** | {torch.get_num_threads()} |"
                )
                assert seconds > 0 and flops > 0
    report["eval"] = [
        "## Grasp-value evaluations per second",
        "",
        f"Q(o, a) of {EVAL_CANDIDATES} candidates uniform in the workspace (one (1, N) call of `GraspValueModel.values`), "
        "1-view model on one view, 3-view model on three; the image features are encoded beforehand (not timed).",
        "*forward + backward to the poses* = the values and `torch.autograd.grad` w.r.t. position and quaternion (a policy",
        "step's work without Adam). *chunk* = candidates per field call (`-`: all at once, as the planning path calls it).",
        f"Best of {REPEATS} after a counted warm-up. MFLOP per candidate counted with FlopCounterMode; the reference is "
        "(M, W) @ (W, W) with M = candidates x 42 x views, forward only or forward + backward to the left operand.",
        "",
        "| preset | views | candidates | mode | chunk | ms per batch | evaluations/s | MFLOP per candidate | GFLOP/s "
        "| matmul GFLOP/s | ratio | threads |",
        "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
    ]
    report["notes"] = [
        "## Notes",
        "",
        *report.get("late_notes", []),
        threads_row_note(),
        "- Backbone and readout are randomly initialised: the cost does not depend on the weights.",
        "- FlopCounterMode counts matmuls, convolutions and attention (forward, backward, forward-mode tangents); "
        "grid_sample, the encodings, gathers and elementwise work count zero, so the achieved FLOP/s is what the",
        "  matmul work gets per second of the whole call. The jacobian path's forward-mode tangents are counted as they run.",
    ]
