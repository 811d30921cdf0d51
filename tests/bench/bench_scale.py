"""Benchmark: one backbone, readout and policy step at the `paper` preset's full scale on this machine
(`shared.studies.scale_check`, as `fedgrasp scale-check`), with the thesis schedule's FLOPs and its wall time
projected onto one GPU of a stated FLOP/s.

Batch 1 for the two training steps (the thesis's batches: 8 and 16) and 256 of the 8,000 candidates for the
policy step: FLOPs scale linearly in each, so the projection multiplies them out. It measures and reports;
it asserts only that each step ran, moved its weights and gave a finite loss.

Output: stdout, and `$FEDGRASP_BENCH_OUT/scale.md` (default: `bench-results/scale.md` in the repo).
"""

from __future__ import annotations

import benchkit
import torch

from shared.config.presets import get_preset
from shared.studies.scale_check import check_steps

GPU_FLOPS = 25e12  # sustained FP32 FLOP/s assumed for one H100-class GPU (~37 % of an H100 SXM's 67 TFLOP/s)
# a smoke run (benchkit.SMOKE) measures tiny's steps, with tiny's policy batch of candidates, only to show that
# the check still runs: its projection is not the paper's
PRESET, CANDIDATES = ("tiny", 32) if benchkit.SMOKE else ("paper", 256)
# per step kind: (thesis steps, thesis batch, the batch measured); the policy: candidate-steps of one plan
SCHEDULE = {"backbone": (500_000, 8, 1), "readout": (102_400, 16, 1), "policy": (8_000 * 32, 1, CANDIDATES)}

report = benchkit.report_fixture(
    "scale.md", "# The paper preset's steps, measured and projected (`tests/bench/bench_scale.py`)", ("steps",)
)
threads = benchkit.threads_fixture()


def test_paper_steps(report, threads):
    preset = get_preset(PRESET)
    figures = check_steps(preset, torch.device("cpu"), compile=False, candidates=SCHEDULE["policy"][2])
    rows = []
    for f in figures:
        assert f.ok(), f
        steps, batch, measured = SCHEDULE[f.name]
        total = f.gflop * 1e9 * steps * batch / measured
        rows.append(
            f"| {f.name} | {f.batch} | {f.seconds:.2f} | {f.peak_gib:.2f} | {f.gflop:,.1f} | "
            f"{steps:,} x {batch} / {measured} | {total:.2e} | **{total / GPU_FLOPS / 3600:,.2f}** | {torch.get_num_threads()} |"
        )
    report["steps"] = [
        *(
            [f"A smoke run: the `{PRESET}` preset's steps, not paper's; the projection below is not the paper's.", ""]
            if benchkit.SMOKE
            else []
        ),
        "One step of each on CPU (`check_steps`, eager, random weights). *FLOP per run* = the step's GFLOP x thesis",
        f"steps x thesis batch / measured batch (the policy: candidate-steps of one plan, 8,000 x 32, over the {CANDIDATES} measured).",
        f"*GPU hours* = FLOP per run / {GPU_FLOPS:.1e} FLOP/s (FlopCounterMode counts matmuls, convolutions and attention",
        "only: a lower bound on time). *peak GiB*: this process's peak resident memory so far.",
        "",
        "| step | one step of | CPU s | peak GiB | GFLOP | steps x batch / measured | FLOP per run | GPU hours | threads |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|",
        *rows,
        "",
    ]
