"""Where `server --resume` goes on after a hard kill at any moment: the newest
checkpoint that loads and is finite, temporaries removed, metrics trimmed to the rounds kept."""

from __future__ import annotations

import json

import torch

from server.resume import resume_point
from shared.engine.checkpoint import save_checkpoint


def run_with_rounds(tmp_path, rounds: int):
    run = tmp_path / "run"
    for r in range(rounds + 1):
        save_checkpoint(run / "rounds" / f"round-{r:04d}", {"w": torch.full((3,), float(r))}, {"round": r})
    (run / "metrics.jsonl").write_text("".join(json.dumps({"round": r}) + "\n" for r in range(rounds + 1)))
    return run


def rounds_in(run) -> list[int]:
    return [json.loads(ln)["round"] for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_hard_kill_resume_continues_from_the_last_round(tmp_path):
    run = run_with_rounds(tmp_path, 2)
    point = resume_point(run)
    assert (point.round, point.checkpoint.name, point.skipped, point.dropped_lines) == (
        2,
        "round-0002.safetensors",
        [],
        0,
    )


def test_hard_kill_mid_write_leaves_temporaries_and_a_torn_line_which_resume_removes(tmp_path):
    run = run_with_rounds(tmp_path, 2)
    (run / "rounds" / ".round-0003.safetensors.abcd.tmp").write_bytes(b"\0" * 100)
    (run / ".federation.json.x1.tmp").write_text("{")
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"round": 3, "clie')  # killed while writing round 3's line
    point = resume_point(run)
    assert point.round == 2 and len(point.removed) == 2 and not list(run.rglob("*.tmp"))
    assert point.dropped_lines == 1 and rounds_in(run) == [0, 1, 2]


def test_hard_kill_between_a_rounds_line_and_its_checkpoint_reruns_that_round(tmp_path):
    run = run_with_rounds(tmp_path, 1)
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"round": 2}) + "\n")  # the line is written first; then the kill
    point = resume_point(run)
    assert point.round == 1 and rounds_in(run) == [0, 1]


def test_hard_kill_resume_falls_back_past_a_torn_or_non_finite_checkpoint(tmp_path):
    run = run_with_rounds(tmp_path, 3)
    path = run / "rounds" / "round-0003.safetensors"
    path.write_bytes(path.read_bytes()[:20])  # torn (a disk that lied about its sync)
    save_checkpoint(run / "rounds" / "round-0002", {"w": torch.tensor([1.0, float("nan"), 0.0])}, {"round": 2})
    point = resume_point(run)
    assert point.round == 1 and point.checkpoint.name == "round-0001.safetensors"
    assert "round-0003.safetensors is not a readable safetensors checkpoint" in point.skipped[0]
    assert "w is not finite" in point.skipped[1]
    assert rounds_in(run) == [0, 1]


def test_hard_kill_before_round_0_starts_again_from_new_weights(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "federation.json").write_text("{}")
    (run / "metrics.jsonl").write_text('{"rou')
    point = resume_point(run)
    assert (point.round, point.checkpoint) == (0, None) and rounds_in(run) == []
