"""`fedgrasp study convergence`: the rule that reads the curve, the steps axis, and the study end to end at tiny."""

from __future__ import annotations

import json

import pytest

from shared.commands import main as fedgrasp
from shared.studies.convergence_report import site_steps, within_from
from shared.studies.reference import BACKBONES


def rows(*intervals):
    return [
        {"round": 10 * (k + 1), "low": lo, "high": hi, "difference": (lo + hi) / 2}
        for k, (lo, hi) in enumerate(intervals)
    ]


def test_fed_is_within_pool_from_the_first_round_after_which_every_interval_holds_zero():
    assert within_from(rows((-0.3, -0.1), (-0.2, 0.05), (-0.1, 0.1))) == 20
    assert within_from(rows((-0.2, 0.1), (-0.3, -0.05), (-0.1, 0.1))) == 30  # left the interval again at 20
    assert within_from(rows((-0.3, -0.1), (-0.2, -0.01))) is None
    assert within_from(rows((-0.1, 0.1), (0.0, 0.2))) == 10  # an end at 0 holds it
    nan = float("nan")
    one_scene = [{"round": 10, "low": nan, "high": nan, "difference": 0.0}]
    assert within_from(one_scene) == 10 and within_from([{**one_scene[0], "difference": -0.5}]) is None


def test_site_steps_count_one_site_per_round(tmp_path):
    pool = tmp_path / "runs" / "pool"
    pool.mkdir(parents=True)
    (pool / "config.json").write_text(json.dumps({"steps_per_epoch": 40}))
    assert site_steps(tmp_path, "pool", 3) == 120
    fed = tmp_path / "runs" / "fed"
    fed.mkdir()
    lines = [{"round": 0, "clients": []}]
    for r in (1, 2, 3):  # four sites of 10, 10, 12 and 8 steps; one rejected in round 2 is not counted
        clients = [{"status": "accepted", "metrics": {"steps": s}} for s in (10, 10, 12, 8)]
        if r == 2:
            clients[3] = {"status": "rejected", "metrics": {"steps": 1000}}
        lines.append({"round": r, "clients": clients})
    (fed / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert site_steps(tmp_path, "fed", 1) == 10
    assert site_steps(tmp_path, "fed", 3) == pytest.approx(10 + 32 / 3 + 10)


@pytest.mark.slow
def test_tiny_convergence_study_end_to_end(tmp_path, ycb_root, capsys):
    run = tmp_path / "conv"
    args = ["study", "convergence", "--preset", "tiny", "--run-dir", str(run), "--vit-weights", "none"]
    args += ["--ycb-root", str(ycb_root)]
    assert fedgrasp(args) == 0
    result = json.loads((run / "convergence.json").read_text())
    assert result["rounds"] == [1, 2]
    for name in BACKBONES:
        points = result["points"][name]
        assert [p["round"] for p in points] == [1, 2]
        assert points[0]["site_steps"] < points[1]["site_steps"]  # steps accumulate over rounds
        assert all(0 <= p["strict_success"] <= 1 and p["psnr"] > 0 and p["objects"] >= 1 for p in points)
        probe = json.loads((run / "points" / f"{name}-r0002-probe.json").read_text())
        assert probe["settings"]["scene_seed"] == 3000 and probe["episodes_file"]
    # each pool-fed site sees all four scenarios per round, as pool does; a fed site only its own
    pool, pool_fed, fed = (result["points"][n][-1]["site_steps"] for n in BACKBONES)
    assert pool_fed == pytest.approx(pool, rel=0.05) and fed < 0.5 * pool
    # the two rounds' backbones differ (round 1's checkpoint is not the final one)
    assert (run / "runs" / "pool" / "checkpoints").is_dir()
    nvs = [json.loads((run / "points" / f"pool-r{r:04d}-nvs.json").read_text())["backbone"] for r in (1, 2)]
    assert nvs[0] != nvs[1]
    report = (run / "report.md").read_text()
    assert "## Results" in report and "convergence.png" in report and (run / "convergence.png").exists()
    assert ("fed is within the interval of pool from round" in report) != (
        "fed does not come within the interval of pool" in report
    )
    for name in BACKBONES:
        for p in result["points"][name]:
            assert f"| {name} | {p['round']} | {p['site_steps']:.0f} | {p['psnr']:.2f} |" in report
    capsys.readouterr()
    assert fedgrasp([*args, "--resume"]) == 0  # every stage done: same report
    assert (run / "report.md").read_text().split("## Wall time")[0] == report.split("## Wall time")[0]


def test_data_from_is_the_convergence_studys_option_only(tmp_path, ycb_root, capsys):
    code = fedgrasp(["study", "views", "--run-dir", str(tmp_path / "v"), "--data-from", str(tmp_path)])
    assert code != 0 and "--data-from: an option of the convergence study only" in capsys.readouterr().err
    code = fedgrasp(
        ["study", "convergence", "--run-dir", str(tmp_path / "c"), "--data-from", str(tmp_path)]
        + ["--vit-weights", "none", "--ycb-root", str(ycb_root)]
    )
    assert code != 0 and "not a comparison's run directory" in capsys.readouterr().err
