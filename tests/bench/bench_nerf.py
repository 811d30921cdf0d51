"""Benchmark: mVNeRF training-step throughput, the field's achieved FLOP/s and the data-loading share.

Run with `make bench` (pytest -s, so the tables are printed). It measures and reports; it asserts only
that every measurement ran, never a timing threshold.

Part 1 (training steps): for the `tiny` and `small` presets a prism-simple dataset (no demonstrations) is
rendered at the preset's image size with the real `scenarios render` command, a freshly initialised
`MVNeRF` is trained with `train_epoch` through the real DataLoader path (3 source views, the preset's
batch size, rays per sample and `workers`), and the per-step `data_seconds` / `compute_seconds` that
`train_epoch` hands to `on_step` are collected. The first steps are warm-up and not counted; the dataset
holds enough scenes that all steps of a run fall in one epoch, so the DataLoader (and its worker
processes) start once per run; that first wait is reported on its own. Each preset is run a second
time with the other `workers` setting (0 <-> 1) for the data-share comparison. Goal of the issue:
data waiting < 5% of a step.

Part 2 (field FLOP/s): on the inputs of one training step (same batch, rays and sample counts: the coarse
field on the coarse samples, the fine field on the union of coarse and fine samples) the two field
calls are timed forward (autograd recording, as in training) and forward + backward (gradients reach the
parameters and the feature grid, as in training). Their matmul FLOPs are counted analytically from the
Linear layers (2 * rows * in * out; rows = B*V*R*S for the input layer and the f1 blocks, B*R*S after
the mean over views; backward = 2x forward). A `torch.matmul` of shape (B*V*R*S, width) @ (width, width),
repeated to the same FLOPs, is timed in the same run as the reference. Goal: field / matmul >= 0.6.
The field is also timed in pieces: `sample_views` (projection + two grid_samples), the input encoding
(direction normalisation, positional encodings), the MLP stack (the input layer split by input part,
f1 on flat rows, mean, f2, heads) on ready inputs and the Linear layers alone (bare F.linear calls of
the same shapes). What-ifs, measured the same way and marked as such: the Linear layers without bias,
the input layer on the concatenated input (the form before the per-view input layer), and fields of the goals' widths
(64: the width `small` had when the goals were set; 128: paper's) on the same inputs. Goals:
>= 0.45 at width 64, >= 0.55 at width 128.

Threads (`benchkit.threads_fixture`): torch gets `$FEDGRASP_BENCH_THREADS` threads if set, else one per usable
core, unless a probe finds the cores busy with other processes (then OpenMP's fork/join waits for a descheduled
thread on every parallel op, which costs milliseconds per op), in which case it falls back to 1 thread and says so.

Output: stdout, and `$FEDGRASP_BENCH_OUT/nerf.md` (default: `bench-results/nerf.md` in the repo).
"""

from __future__ import annotations

import dataclasses
import math
import resource
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import benchkit
import pytest
import torch
import torch.nn.functional as F
from benchkit import (
    best_of,
    elementwise_probe,
    fresh_backbone,
    load_average,
    recheck_threads,
)
from torch import nn
from torch.utils.data import default_collate

from scenarios.cli import main as scenarios_main
from shared.config.presets import get_preset
from shared.engine.training import step_generator
from shared.nerf.data import ViewSampleDataset
from shared.nerf.field import MultiViewField, SourceViews, sample_views, split_linear
from shared.nerf.model import MVNeRF
from shared.nerf.sampler import stratified_samples
from shared.nerf.train import (
    epoch_loader,
    make_optimizer,
    sample_target_rays,
    train_epoch,
)

SEED = 0
SOURCE_VIEWS = 3
VIEWS_PER_SCENE = 6
FLOP_GOALS = {64: 0.45, 128: 0.55}  # field width -> goal of field / matmul, forward + backward
DATA_GOAL = 0.05
# Per preset: (warm-up steps, timed steps) of the run with the preset's workers, and of the comparison
# run with the other workers setting; a smoke run (benchkit.SMOKE) takes a step or two of each at tiny.
STEP_PLAN = benchkit.presets(
    {"tiny": ((1, 2), (1, 1)) if benchkit.SMOKE else ((3, 20), (2, 10)), "small": ((2, 8), (1, 5))}
)
REPEATS = 1 if benchkit.SMOKE else 3  # micro-timings (part 2): best of this many, after one warm-up run
LATE_NOTE = "the tables from there on use 1 thread"  # what a late drop to 1 thread applies to


log = benchkit.logger("bench_nerf")


# --- fixtures -----------------------------------------------------------------------------------
report = benchkit.report_fixture(
    "nerf.md",
    "# mVNeRF training throughput (`tests/bench/bench_nerf.py`)",
    ("machine", "threads", "steps", "flops", "pieces", "profile", "notes"),
)
threads = benchkit.threads_fixture(
    probe_in_reason=False,
    details=lambda: (
        f"; interop threads {torch.get_num_interop_threads()}; DataLoader workers run with 1 torch thread each"
    ),
)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, threads) -> dict[str, Path]:
    """Per preset, a prism-simple dataset at the preset's image size, big enough for one epoch per run."""
    out = tmp_path_factory.mktemp("nerf-bench-data")
    paths = {}
    for name, plans in STEP_PLAN.items():
        batch = get_preset(name).nerf_train.batch_size
        scenes = batch * max(warm + timed for warm, timed in plans)
        path = out / f"{name}.mcap"
        t = time.perf_counter()
        assert (
            scenarios_main(
                [
                    "render",
                    "--scenario",
                    "prism-simple",
                    "--scenes",
                    str(scenes),
                    "--views",
                    str(VIEWS_PER_SCENE),
                    "--preset",
                    name,
                    "--seed",
                    str(SEED),
                    "--no-demos",
                    "--out",
                    str(path),
                ]
            )
            == 0
        )
        log(f"rendered {name}: {scenes} scenes x {VIEWS_PER_SCENE} views in {time.perf_counter() - t:.1f} s")
        paths[name] = path
    return paths


def samples_per_ray(name: str) -> tuple[int, int]:
    """Field queries per ray: (coarse field, fine field); the fine field evaluates coarse + fine samples."""
    s = get_preset(name).nerf.sampling
    return s.coarse, s.coarse + s.fine if s.fine else s.coarse


# --- part 1: training steps -----------------------------------------------------------------------
@dataclass
class StepRun:
    workers: int
    steps: int
    data: list[float]  # seconds per timed step
    compute: list[float]
    first_wait: float  # data wait of the run's first step (loader + worker start-up, first batch)
    sys_seconds: float  # kernel CPU time of this process over the timed steps (page faults, ...)
    minor_faults: int  # over the timed steps

    @property
    def step_seconds(self) -> float:
        return (sum(self.data) + sum(self.compute)) / self.steps

    @property
    def data_share(self) -> float:
        return sum(self.data) / (sum(self.data) + sum(self.compute))


def run_steps(
    model: MVNeRF, optimizer, dataset: ViewSampleDataset, name: str, workers: int, warm: int, timed: int, epoch: int
) -> StepRun:
    cfg = dataclasses.replace(get_preset(name).nerf_train, workers=workers)
    records: list[tuple[float, float, float, int]] = []

    def on_step(_, stats):
        usage = resource.getrusage(resource.RUSAGE_SELF)  # this process only (not DataLoader workers)
        records.append((stats["data_seconds"], stats["compute_seconds"], usage.ru_stime, usage.ru_minflt))

    result = train_epoch(
        model,
        optimizer,
        epoch_loader(dataset, cfg, SEED),
        cfg,
        epoch=epoch,
        global_step=1000 * epoch,
        total_steps=10_000,
        seed=SEED,
        device=torch.device("cpu"),
        max_steps=warm + timed,
        on_step=on_step,
    )
    assert result.steps == warm + timed == len(records), "the run ended early (dataset too small for one epoch?)"
    assert math.isfinite(result.loss)
    kept = records[warm:]
    return StepRun(
        workers,
        timed,
        [r[0] for r in kept],
        [r[1] for r in kept],
        records[0][0],
        kept[-1][2] - records[warm - 1][2],
        kept[-1][3] - records[warm - 1][3],
    )


def item_seconds(dataset: ViewSampleDataset, count: int = 8) -> float:
    """Mean seconds of one `dataset[k]` in this process (MCAP read, PNG decode, tensors)."""
    dataset[0]
    t = time.perf_counter()
    for k in range(count):
        dataset[k % len(dataset)]
    return (time.perf_counter() - t) / count


def test_training_throughput(report, threads, datasets):
    recheck_threads(report, LATE_NOTE)
    rows, step_times = [], {}
    for name, ((warm, timed), (alt_warm, alt_timed)) in STEP_PLAN.items():
        preset = get_preset(name)
        cfg = preset.nerf_train
        dataset = ViewSampleDataset([datasets[name]], num_sources=SOURCE_VIEWS, seed=SEED)
        per_item = item_seconds(dataset)
        model = fresh_backbone(name, SEED)
        optimizer = make_optimizer(model, cfg)
        other = 1 if cfg.workers == 0 else 0
        runs = []
        for epoch, (workers, w, n) in enumerate(((cfg.workers, warm, timed), (other, alt_warm, alt_timed))):
            log(f"steps: {name}, workers={workers}, {w} warm-up + {n} timed")
            runs.append(run_steps(model, optimizer, dataset, name, workers, w, n, epoch))
        step_times[name] = statistics.mean(runs[0].compute)
        rays = cfg.batch_size * cfg.rays_per_sample
        coarse, fine = samples_per_ray(name)
        for run in runs:
            step = run.step_seconds
            share = run.data_share
            rows.append(
                f"| {name} | {preset.render.width}x{preset.render.height} | {cfg.batch_size} x {cfg.rays_per_sample} | "
                f"{coarse} + {fine} | {run.workers}{' (preset)' if run.workers == cfg.workers else ''} | {run.steps} | "
                f"{step:.3f} | {1 / step:.2f} | {rays / step:,.0f} | {rays * (coarse + fine) / step:,.0f} | "
                f"{statistics.mean(run.data) * 1e3:.1f} / {statistics.mean(run.compute) * 1e3:.0f} | "
                f"**{100 * share:.1f}%** | {'yes' if share < DATA_GOAL else 'no'} | {run.first_wait:.2f} | "
                f"{per_item * 1e3:.1f} ({cfg.batch_size * per_item * 1e3:.0f}) | "
                f"{100 * run.sys_seconds / (step * run.steps):.0f}% / {run.minor_faults / run.steps:,.0f} |"
            )
            assert step > 0 and run.steps > 0
    report["step_compute"] = step_times
    report["steps"] = [
        "## Training steps (`train_epoch`, real DataLoader path)",
        "",
        f"prism-simple, {VIEWS_PER_SCENE} views per scene, {SOURCE_VIEWS} source views + 1 target per sample, fresh model "
        "(random ViT), Adam. Steps after the warm-up, all in one epoch. *step s* = mean of data wait + compute per step;",
        "rays/s = batch x rays per sample / step s; samples/s counts field queries per ray (coarse field + fine field, "
        "the fine field evaluates the union of coarse and fine samples; f1 runs once more per source view on top).",
        f"*data share* = data wait / (data wait + compute) over the timed steps (goal < {100 * DATA_GOAL:.0f}%). "
        "*first wait* = the run's first batch (DataLoader and worker start, once per epoch; not in the share). "
        "*item ms* = one `dataset[k]` in the main process (x batch in brackets). *sys / faults* = this process's kernel CPU",
        "time as a share of the steps' wall time, and minor page faults per step (fresh memory the allocator maps and touches).",
        "",
        "| preset | image | batch x rays | field queries/ray (coarse + fine field) | workers | timed steps | step s | steps/s | rays/s "
        "| samples/s | ms/step data / compute | data share | meets goal | first wait s | item ms (x batch) | sys / faults per step |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---|---:|---|---:|---:|---:|",
        *rows,
        "",
    ]


# --- part 2: the field's FLOP/s -------------------------------------------------------------------
@dataclass
class FieldCall:
    label: str  # "coarse" / "fine"
    field: MultiViewField
    points: torch.Tensor  # (B, N, 3) world
    dirs: torch.Tensor  # (B, N, 3)
    sources: SourceViews  # features require grad, as in training
    views: int

    @property
    def rows_per_view(self) -> int:  # B * V * N: the input layer and f1
        return self.points.shape[0] * self.views * self.points.shape[1]

    @property
    def rows(self) -> int:  # B * N: f2 and the heads
        return self.points.shape[0] * self.points.shape[1]


def linear_shapes(call: FieldCall) -> list[tuple[int, nn.Linear]]:
    """(rows, layer) for every Linear of the field in one forward pass."""
    return [
        (call.rows_per_view if name.startswith(("input", "f1")) else call.rows, module)
        for name, module in call.field.named_modules()
        if isinstance(module, nn.Linear)
    ]


def forward_flops(call: FieldCall) -> int:
    return sum(2 * rows * layer.in_features * layer.out_features for rows, layer in linear_shapes(call))


def step_calls(model: MVNeRF, name: str, batch: dict) -> list[FieldCall]:
    """The two field calls of a training step on `batch`, with the step's ray and sample counts."""
    preset = get_preset(name)
    s = preset.nerf.sampling
    generator = step_generator(SEED, 0, torch.device("cpu"))
    model.train()
    with torch.no_grad():
        enc = model.encode(batch["src_images"], batch["src_K"], batch["src_camera_from_world"])
    sources = SourceViews(enc.features.detach().requires_grad_(True), enc.images, enc.K, enc.camera_from_world)
    origins, dirs, _ = sample_target_rays(batch, preset.nerf_train.rays_per_sample, generator)
    B, R = origins.shape[:2]
    calls = []
    for label, field, count in zip(("coarse", "fine"), (model.coarse, model.fine), samples_per_ray(name)):
        t = stratified_samples(s.near, s.far, count, (B, R), True, generator)
        points = (origins[:, :, None] + t[..., None] * dirs[:, :, None]).reshape(B, R * count, 3)
        calls.append(
            FieldCall(
                label,
                field,
                points,
                dirs[:, :, None].expand(B, R, count, 3).reshape(B, R * count, 3),
                sources,
                sources.num_views,
            )
        )
    return calls


def concat_input(field: MultiViewField, encoded, sampled):
    """What-if (the form before the per-view input layer): the input layer on the concatenated per-view input."""
    return field.input(torch.cat([encoded, sampled], -1))


class Piece:
    """A function of fixed inputs, timed forward and forward + backward (upstream gradients of ones)."""

    def __init__(self, fn, grad_inputs: list[torch.Tensor], params: list[nn.Parameter]):
        self.fn, self.grad_inputs, self.params = fn, grad_inputs, params
        self.ones = None

    def _clear(self):
        for t in [*self.grad_inputs, *self.params]:
            t.grad = None

    def forward(self):
        self._clear()
        return self.fn()

    def forward_backward(self):
        outs = self.forward()
        if self.ones is None:
            self.ones = [torch.ones_like(o) for o in outs]
        torch.autograd.backward(outs, self.ones)

    def times(self) -> tuple[float, float]:
        return best_of(self.forward, REPEATS), best_of(self.forward_backward, REPEATS)


# Pieces of one field call: the whole call, the three that make it up (PARTITION), and comparisons.
PIECES = {
    "field": "field (whole call)",
    "sample": "sample_views (projection + 2 grid_sample)",
    "encoding": "input encoding (dir norm, PE of x and d; backward to x, as on the policy's path)",
    "mlp": "MLP stack (split input layer, Linears + ReLU, residuals, mean, heads)",
    "linear": "Linear layers alone (bare F.linear, same shapes)",
    "linear_nobias": "what-if: Linear layers alone without bias",
    "input": "encoding + input layer, as in the field (split by input part, no concatenation)",
    "input_concat": "what-if: encoding + input layer on the concatenated input (the form before)",
}
PARTITION = ("sample", "encoding", "mlp")


def call_pieces(call: FieldCall) -> dict[str, Piece]:
    field, params = call.field, list(call.field.parameters())
    with torch.no_grad():
        x, d, sampled = sample_views(call.sources, call.points, call.dirs)
        encoded = field.encodings(x, d)
    sampled = sampled.requires_grad_(True)
    features = call.sources.features
    input_params = list(field.input.parameters())

    def full():
        out = field(call.points, call.dirs, call.sources)
        return [out.density, out.rgb]

    def mlp():
        out = field.mlp(encoded, sampled)
        return [out.density, out.rgb]

    # Bare F.linear of every layer's shape; every input needs its gradient, as in the field (the input
    # layer's reaches the feature grid, the others' are activations). One input per layer, so no
    # gradient is accumulated across layers.
    layers = [(torch.randn(rows, layer.in_features).requires_grad_(True), layer) for rows, layer in linear_shapes(call)]
    layer_inputs = [inp for inp, _ in layers]

    return {
        "field": Piece(full, [features], params),
        "sample": Piece(lambda: [sample_views(call.sources, call.points, call.dirs)[2]], [features], []),
        "encoding": Piece(lambda: [field.encodings(x.requires_grad_(True), d)], [x], []),
        "mlp": Piece(mlp, [sampled], params),
        "linear": Piece(
            lambda: [F.linear(inp, layer.weight, layer.bias) for inp, layer in layers], layer_inputs, params
        ),
        "linear_nobias": Piece(
            lambda: [F.linear(inp, layer.weight) for inp, layer in layers],
            layer_inputs,
            [layer.weight for _, layer in layers],
        ),
        "input": Piece(lambda: [split_linear(field.input, [field.encodings(x, d), sampled])], [sampled], input_params),
        "input_concat": Piece(lambda: [concat_input(field, field.encodings(x, d), sampled)], [sampled], input_params),
    }


def matmul_reference(call: FieldCall, flops: int) -> tuple[float, int]:
    """Best seconds of (B*V*N, width) @ (width, width) repeated to `flops`, and the FLOPs it did."""
    width = call.field.cfg.width
    a, b = torch.randn(call.rows_per_view, width), torch.randn(width, width)
    out = torch.empty(call.rows_per_view, width)
    one = 2 * call.rows_per_view * width * width
    repeats = max(1, round(flops / one))

    def run():
        for _ in range(repeats):
            torch.matmul(a, b, out=out)

    return best_of(run, REPEATS), repeats * one


@dataclass
class FlopTotals:
    flops: int = 0  # forward, Linear layers
    fwd: float = 0.0
    fwdbwd: float = 0.0
    ref: float = 0.0
    ref_flops: int = 0

    def add(self, flops: int, fwd: float, fwdbwd: float, ref: float, ref_flops: int) -> None:
        self.flops += flops
        self.fwd += fwd
        self.fwdbwd += fwdbwd
        self.ref += ref
        self.ref_flops += ref_flops


def meets(width: int | str, ratio: float) -> str:
    goal = FLOP_GOALS.get(int(width)) if str(width).isdigit() else None
    return "no goal at this width" if goal is None else f"{'yes' if ratio >= goal else 'no'} (>= {goal})"


def flop_row(name: str, label: str, width: int | str, rows: str, t: FlopTotals) -> str:
    ref_rate = t.ref_flops / t.ref
    fwd_rate, fb_rate = t.flops / t.fwd, 3 * t.flops / t.fwdbwd
    return (
        f"| {name} | {label} | {rows} | {width} | {t.flops / 1e9:.2f} | {1e3 * t.fwd:.0f} / {1e3 * t.fwdbwd:.0f} | "
        f"{fwd_rate / 1e9:.1f} | {fb_rate / 1e9:.1f} | {ref_rate / 1e9:.1f} | {fwd_rate / ref_rate:.2f} | "
        f"**{fb_rate / ref_rate:.2f}** | {meets(width, fb_rate / ref_rate)} |"
    )


def time_call(call: FieldCall, pieces: tuple[str, ...]) -> tuple[dict[str, tuple[float, float]], float, int]:
    """(forward, forward + backward) seconds per piece, and the reference matmul's seconds and FLOPs."""
    built = call_pieces(call)
    timed = {key: built[key].times() for key in pieces}
    del built
    ref_s, ref_flops = matmul_reference(call, forward_flops(call))
    assert all(f > 0 and fb > 0 for f, fb in timed.values()) and ref_s > 0
    return timed, ref_s, ref_flops


def test_field_flops(report, threads, datasets):
    recheck_threads(report, LATE_NOTE)
    flop_rows, piece_rows = [], []
    for name in STEP_PLAN:
        preset = get_preset(name)
        dataset = ViewSampleDataset([datasets[name]], num_sources=SOURCE_VIEWS, seed=SEED)
        batch = default_collate([dataset[k] for k in range(preset.nerf_train.batch_size)])
        model = fresh_backbone(name, SEED)
        calls = step_calls(model, name, batch)
        total = FlopTotals()
        piece_times = {key: [0.0, 0.0] for key in PIECES}
        for call in calls:
            log(f"field: {name} {call.label}, {call.rows_per_view:,} rows per view")
            timed, ref_s, ref_flops = time_call(call, tuple(PIECES))
            for key, (f, fb) in timed.items():
                piece_times[key][0] += f
                piece_times[key][1] += fb
            one = FlopTotals()
            one.add(forward_flops(call), *timed["field"], ref_s, ref_flops)
            total.add(forward_flops(call), *timed["field"], ref_s, ref_flops)
            flop_rows.append(
                flop_row(name, call.label, call.field.cfg.width, f"{call.rows_per_view:,} / {call.rows:,}", one)
            )
        step = report.get("step_compute", {}).get(name)
        share = f" ({100 * total.fwdbwd / step:.0f}% of a step's compute)" if step else ""
        flop_rows.append(flop_row(name, f"**both calls**{share}", preset.nerf.field.width, "", total))

        # What-if: the same inputs through fields of each goal's width (the whole field and the reference; no smoke run)
        for width in (w for w in FLOP_GOALS if w != preset.nerf.field.width and not benchkit.SMOKE):
            wide_cfg = dataclasses.replace(preset.nerf.field, width=width)
            wide = FlopTotals()
            for call in calls:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(SEED)
                    field = MultiViewField(wide_cfg, preset.nerf.encoder.feature_channels)
                wide_call = dataclasses.replace(call, field=field)
                log(f"field: {name} {call.label} at width {width} (what-if)")
                timed, ref_s, ref_flops = time_call(wide_call, ("field",))
                wide.add(forward_flops(wide_call), *timed["field"], ref_s, ref_flops)
            flop_rows.append(flop_row(name, f"what-if: both calls at width {width}", width, "", wide))

        whole_f, whole_fb = piece_times["field"]
        for key, (pf, pfb) in piece_times.items():
            rate = ""
            if key in ("mlp", "linear", "linear_nobias"):
                rate = f"{total.flops / pf / 1e9:.1f} / {3 * total.flops / pfb / 1e9:.1f}"
            piece_rows.append(
                f"| {name} | {PIECES[key]} | {1e3 * pf:.1f} | {1e3 * pfb:.1f} | {100 * pfb / whole_fb:.0f}% | {rate} |"
            )
        derived = {
            "= MLP stack - Linear layers (ReLUs, residual adds, mean, heads' nonlinearities)": [
                piece_times["mlp"][i] - piece_times["linear"][i] for i in (0, 1)
            ],
            "= field - (sample_views + encoding + MLP stack) (glue, allocation, noise)": [
                piece_times["field"][i] - sum(piece_times[k][i] for k in PARTITION) for i in (0, 1)
            ],
        }
        for label, (pf, pfb) in derived.items():
            piece_rows.append(
                f"| {name} | {label} | {1e3 * pf:.1f} | {1e3 * pfb:.1f} | {100 * pfb / whole_fb:.0f}% | |"
            )
        piece_rows.append(
            f"| {name} | reference matmul at the field's FLOPs | {1e3 * total.ref:.1f} | {1e3 * 3 * total.ref:.1f} (x3) "
            f"| {100 * 3 * total.ref / whole_fb:.0f}% | {total.ref_flops / total.ref / 1e9:.1f} |"
        )
    report["flops"] = [
        "## Field FLOP/s against `torch.matmul` (same run, same threads)",
        "",
        "The two field calls of one training step (coarse: coarse samples; fine: coarse + fine samples), on a real",
        "batch's sources and rays. FLOPs: the Linear layers' matmuls only, counted analytically "
        "(2 * rows * in * out per layer; rows = B*V*R*S for the input layer and f1, B*R*S for f2 and the heads).",
        "Forward is timed with autograd recording (as in training); forward + backward counts 3x the forward FLOPs.",
        "Reference: `torch.matmul` of (B*V*R*S, width) @ (width, width) repeated to the same FLOPs. "
        f"Best of {REPEATS} after a warm-up. Goals: field / matmul (bold: forward + backward) >= "
        + ", ".join(f"{g} at width {w}" for w, g in FLOP_GOALS.items())
        + ".",
        "*What-if* rows: freshly initialised fields of each goal's width on the same inputs (not a preset's field).",
        "",
        "| preset | call | rows per view / after mean | width | fwd GFLOP | ms fwd / fwd+bwd | field GFLOP/s fwd | field GFLOP/s fwd+bwd "
        "| matmul GFLOP/s | ratio fwd | ratio fwd+bwd | meets goal |",
        "|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|---|",
        *flop_rows,
        "",
    ]
    report["pieces"] = [
        "## Where the field's time goes (both calls of a step summed)",
        "",
        "Each piece is timed alone on the same inputs (inputs that need gradients in training get them here too).",
        "sample_views + encoding + MLP stack make up the field; the other rows break the stack down or try an alternative.",
        "*share* = piece's forward + backward over the whole field's forward + backward. GFLOP/s for the MLP stack and the",
        "bare Linear layers use the field's Linear FLOPs (fwd / fwd+bwd = 3x).",
        "",
        "| preset | piece | ms fwd | ms fwd+bwd | share | GFLOP/s fwd / fwd+bwd |",
        "|---|---|---:|---:|---:|---|",
        *piece_rows,
        "",
    ]


# --- part 3: one training step by operator, and what of the value step's work applies -------------
def synthetic_batch(name: str) -> dict:
    """A training batch of the preset's shape (random pixels, cameras 0.6-0.7 m in front): a step's
    cost does not depend on what the images show."""
    preset = get_preset(name)
    cfg, w, h = preset.nerf_train, preset.render.width, preset.render.height
    g = torch.Generator().manual_seed(SEED)
    K = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    poses = torch.stack([torch.eye(4) for _ in range(SOURCE_VIEWS)])
    poses[:, 2, 3] = torch.linspace(0.6, 0.7, SOURCE_VIEWS)
    b = cfg.batch_size
    return {
        "src_images": torch.rand(b, SOURCE_VIEWS, 3, h, w, generator=g),
        "src_K": K.expand(b, SOURCE_VIEWS, 3, 3).clone(),
        "src_camera_from_world": poses.expand(b, -1, -1, -1).clone(),
        "tgt_image": torch.rand(b, 3, h, w, generator=g),
        "tgt_K": K.expand(b, 3, 3).clone(),
        "tgt_world_from_camera": torch.linalg.inv(poses[1]).expand(b, 4, 4).clone(),
    }


def adam_step_ms(model: MVNeRF, **kind) -> float:
    """Best ms of one Adam step over the model's parameters (gradients set once) with `kind`."""
    for q in model.parameters():
        q.grad = torch.randn_like(q)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, **kind)
    return 1e3 * best_of(opt.step, 5 * REPEATS)


def test_training_step_profile(report, threads):
    """The top operators of one training step (`training_step`, the preset's batch), and the one
    change of the value step's kind that applies to training: its hand-written backward to the poses
    needs frozen weights (a training step needs every weight's gradient), so what is left is work the
    step does besides its autograd graph: Adam's per-parameter loop against its fused kernel."""
    from torch.profiler import ProfilerActivity, profile

    from shared.nerf.train import training_step

    name = "tiny" if benchkit.SMOKE else "small"
    preset = get_preset(name)
    model = fresh_backbone(name, SEED)
    optimizer = make_optimizer(model, preset.nerf_train)
    batch, g = synthetic_batch(name), torch.Generator().manual_seed(SEED)
    step = lambda: training_step(model, optimizer, batch, preset.nerf_train, g)  # noqa: E731
    step_s = best_of(step, REPEATS)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(REPEATS):
            step()
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    rows = [
        f"| `{e.key}` | {e.self_cpu_time_total / 1e3 / REPEATS:.1f} | {100 * e.self_cpu_time_total / total:.1f}% "
        f"| {e.count // REPEATS} |"
        for e in events[:10]
    ]
    loop, fused = adam_step_ms(model, foreach=False), adam_step_ms(model, fused=True)
    assert step_s > 0 and loop > 0 and fused > 0 and rows
    report["profile"] = [
        f"## One training step by operator ({name}, `torch.profiler`, {REPEATS} step(s) after a warm-up)",
        "",
        f"Step: {1e3 * step_s:.0f} ms best of {REPEATS} (batch {preset.nerf_train.batch_size} x "
        f"{preset.nerf_train.rays_per_sample} rays, {SOURCE_VIEWS} source views, random weights and pixels).",
        "",
        "| operator | self ms per step | share | calls per step |",
        "|---|---:|---:|---:|",
        *rows,
        "",
        "| Adam step over the backbone's parameters | ms | of the step |",
        "|---|---:|---:|",
        f"| per-parameter loop (`foreach=False`, what training runs) | {loop:.1f} | {loop / (1e3 * step_s):.1%} |",
        f"| fused kernel (`fused=True`) | {fused:.1f} | {fused / (1e3 * step_s):.1%} |",
        "",
        "The fused kernel's weights differ from the loop's by float rounding (about 1e-8 after 50 steps), so",
        "switching would make new backbones differ from the committed runs' (the convergence study reuses the",
        "comparison's models as its 10-round budget): measured here, not switched.",
        "",
    ]


# --- threads --------------------------------------------------------------------------------------
def test_thread_scaling(report, threads):
    """The reference matmul (tiny and small f1 shapes) and the elementwise probe at 1 thread and at each core."""
    one, many, usable = report["threads_probe"]
    counts = sorted({1, usable, threads})
    rows = [
        "| exp over 64k floats (us) | "
        + " | ".join(f"{1e6 * (one if n == 1 else many if n == usable else elementwise_probe(n)):.0f}" for n in counts)
        + " |"
    ]
    saved = torch.get_num_threads()
    try:
        for name in STEP_PLAN:
            preset = get_preset(name)
            cfg = preset.nerf_train
            rows_v = cfg.batch_size * SOURCE_VIEWS * cfg.rays_per_sample * samples_per_ray(name)[1]
            width = preset.nerf.field.width
            a, b, out = torch.randn(rows_v, width), torch.randn(width, width), torch.empty(rows_v, width)
            rates = []
            for n in counts:
                torch.set_num_threads(n)
                rates.append(2 * rows_v * width * width / best_of(lambda: torch.matmul(a, b, out=out), 5) / 1e9)
            rows.append(
                f"| matmul ({rows_v:,}, {width}) @ ({width}, {width}), {name} fine f1 (GFLOP/s) | "
                + " | ".join(f"{r:.1f}" for r in rates)
                + " |"
            )
            assert all(r > 0 for r in rates)
    finally:
        torch.set_num_threads(saved)
    report["threads"] = [
        "## Thread probe (before and after the choice above)",
        "",
        "| measurement | " + " | ".join(f"{n} thread{'s' if n > 1 else ''}" for n in counts) + " |",
        "|---|" + "---:|" * len(counts),
        *rows,
        "",
        "An N-thread elementwise op far slower than the 1-thread one means another process holds a core: every parallel",
        "region then waits for a descheduled OpenMP thread (about one scheduler slice).",
        "",
    ]
    load = load_average()
    report["notes"] = [
        "## Notes",
        "",
        *report.get("late_notes", []),
        f"- All timings use {threads} torch thread(s) in this process; wall clock on a possibly shared machine "
        f"(load average at the end: {load}).",
        "- The ViT is randomly initialised (no weights are needed for timing); step cost does not depend on the weights.",
        "- FLOP counts cover the Linear layers only; grid_sample, encodings and elementwise work are counted as zero, "
        "so the field's achieved FLOP/s is what the Linear work gets per second of the whole field.",
        "- Micro-timings are the best of their repeats, so they mostly miss the page faults of fresh allocations that the",
        "  training steps pay (see *sys / faults*); the whole-field row and the sum of its pieces can differ by that.",
    ]
