"""`fedgrasp study convergence`: the plan of points, the verdicts against the margins, the gaps on
known values, the steps axis, and the study at tiny on a tiny comparison (`check_tiny_convergence_from`,
run by tests/test_compare.py's end-to-end comparison)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shared.commands import main as fedgrasp
from shared.studies.convergence import MARGINS, Point, plan
from shared.studies.convergence_report import psnr_gap, verdict
from shared.studies.reference import BACKBONES


def test_fed_gets_every_seed_at_every_budget_the_others_at_the_ends():
    points = plan((10, 20, 40), 2)
    assert [p for p in points if p.backbone == "fed"] == [Point("fed", s, r) for s in (0, 1) for r in (10, 20, 40)]
    for name in ("pool", "pool-fed"):
        mine = {(p.seed, p.budget) for p in points if p.backbone == name}
        assert mine == {(0, 10), (0, 20), (0, 40), (1, 10), (1, 40)}
    assert len(points) == len(set(points)) == 16


def test_verdicts_against_the_margin():
    m = MARGINS["strict_success"]
    assert verdict(-0.05, 0.08, m) == "equivalent"
    assert verdict(-0.2, -0.01, m) == "worse"  # excludes 0 on the bad side
    assert verdict(-0.12, 0.03, m) == "undecided"  # holds 0 but reaches past the margin
    assert verdict(0.02, 0.3, m) == "better"
    assert verdict(None, None, m) == "undecided" and verdict(float("nan"), 0.0, m) == "undecided"


def _images(values, scenes=4):
    return {"images": [{"scenario": "prism-simple", "scene": k % scenes, "target": k, "psnr": v, "ssim": v / 100}
                       for k, v in enumerate(values)]}  # fmt: skip


def test_the_psnr_gap_is_paired_image_by_image():
    rng = np.random.default_rng(3)
    base = rng.normal(20.0, 3.0, 48)  # images that differ far more than the two models do
    close = psnr_gap(_images(base + 0.1 + rng.normal(0, 0.05, 48)), _images(base))
    assert close["difference"] == pytest.approx(0.1, abs=0.03) and close["verdict"] == "equivalent"
    worse = psnr_gap(_images(base - 1.5 + rng.normal(0, 0.05, 48)), _images(base))
    assert worse["verdict"] == "worse" and worse["high90"] < 0
    # unpaired, the images' own spread would swamp a 0.1 dB difference: the interval shows the pairing
    assert close["high90"] - close["low90"] < 0.2 and close["images"] == 48 and close["scenes"] == 4


def check_tiny_convergence_from(comparison: Path, run: Path, vit: Path, ycb_root: Path, capsys) -> None:
    """The convergence study at tiny on a finished tiny comparison (`make convergence`'s path: its data
    and its 2-round models reused, every point probed and reported; tests/test_compare.py calls this
    after its own checks). Branching a budget from its trunk is checked in tests/test_budgets.py."""
    args = ["study", "convergence", "--preset", "tiny", "--run-dir", str(run), "--vit-weights", str(vit)]
    args += ["--ycb-root", str(ycb_root), "--data-from", str(comparison)]
    assert fedgrasp(args) == 0
    result = json.loads((run / "convergence.json").read_text())
    assert result["budgets"] == [2] and result["margins"] == MARGINS
    for name in BACKBONES:
        points = [p for p in result["points"] if p["backbone"] == name]
        assert [(p["budget"], p["seed"]) for p in points] == [(2, 0)]
        assert all(0 <= p["strict_success"] <= 1 and p["psnr"] > 0 and p["objects"] >= 4 for p in points)
        probe = json.loads((run / "points" / f"{name}-s0-r0002-probe.json").read_text())
        assert probe["settings"]["scene_seed"] == 3000 and len(probe["settings"]["scenes"]) == 4  # all four scenarios
        # the comparison's own 2-round model, not trained again
        backbone = json.loads((run / "backbones" / f"{name}-s0-r0002.json").read_text())
        theirs = json.loads((comparison / "backbones" / f"{name}.json").read_text())
        assert backbone["reused_from"] == str(comparison) and backbone["checkpoint"] == theirs["checkpoint"]
    # each pool-fed site sees all four scenarios per round, as pool does; a fed site only its own
    last = {p["backbone"]: p["site_steps"] for p in result["points"] if p["budget"] == 2}
    assert last["pool-fed"] == pytest.approx(last["pool"], rel=0.05) and last["fed"] < 0.5 * last["pool"]
    assert {(g["a"], g["b"]) for g in result["gaps"]} == {("fed", "pool"), ("pool-fed", "pool"), ("fed", "pool-fed")}
    for g in result["gaps"]:
        assert g["psnr"]["verdict"] in ("equivalent", "worse", "better", "undecided")
    report = (run / "report.md").read_text()
    assert "## Gaps to pool" in report and "convergence.png" in report and (run / "convergence.png").exists()
    for p in result["points"]:
        assert f"| {p['backbone']} | {p['seed']} | {p['budget']} | {p['site_steps']:.0f} | {p['psnr']:.2f} |" in report
    capsys.readouterr()
    assert fedgrasp([*args, "--resume"]) == 0  # every stage done: same report
    assert (run / "report.md").read_text().split("## Wall time")[0] == report.split("## Wall time")[0]


def test_data_from_is_the_convergence_studys_option_only(tmp_path, ycb_root, capsys):
    code = fedgrasp(["study", "views", "--run-dir", str(tmp_path / "v"), "--data-from", str(tmp_path)])
    assert (
        code != 0
        and "--data-from: an option of the convergence, privacy and bandwidth studies only" in capsys.readouterr().err
    )
    code = fedgrasp(
        ["study", "convergence", "--run-dir", str(tmp_path / "c"), "--data-from", str(tmp_path)]
        + ["--vit-weights", "none", "--ycb-root", str(ycb_root)]
    )
    assert code != 0 and "not a comparison's run directory" in capsys.readouterr().err


def test_the_study_goes_on_to_the_extension_budget_only_where_fed_is_not_yet_equivalent():
    from shared.studies.convergence import extended, extension_of

    def gaps(verdict):
        return [{"a": "fed", "b": "pool", "budget": 40, "psnr": {"verdict": verdict}},
                {"a": "pool-fed", "b": "pool", "budget": 40, "psnr": {"verdict": "worse"}}]  # fmt: skip

    assert extension_of(gaps("worse"), 40, 80)["budget"] == 80
    assert extension_of(gaps("undecided"), 40, 80)["budget"] == 80
    assert extension_of(gaps("equivalent"), 40, 80)["budget"] is None  # pool-fed's verdict does not decide
    assert extension_of(gaps("worse"), 40, None)["budget"] is None  # a preset without one
    assert extended({"budget": 80}, 2) == [Point("pool", 0, 80), Point("pool-fed", 0, 80)] + [
        Point("fed", s, 80) for s in (0, 1)
    ]
    assert extended({"budget": None}, 2) == []
