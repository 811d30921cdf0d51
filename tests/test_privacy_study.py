"""`fedgrasp study privacy` at tiny on a tiny comparison (`check_tiny_privacy_from`, run by
tests/test_compare.py's end-to-end comparison): the comparison's models reused at z = 0, each DP
point a real federation under central DP whose ε is what dp-accounting computes, its clip norm the
calibration round's median update norm, and every number of the report from privacy.json."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
from test_privacy import google_epsilons

from shared.commands import main as fedgrasp


def check_tiny_privacy_from(comparison: Path, run: Path, vit: Path, ycb_root: Path, capsys) -> None:
    args = ["study", "privacy", "--preset", "tiny", "--run-dir", str(run), "--vit-weights", str(vit)]
    args += ["--ycb-root", str(ycb_root), "--data-from", str(comparison)]
    assert fedgrasp(args) == 0
    result = json.loads((run / "privacy.json").read_text())
    assert [(r["backbone"], r["noise"]) for r in result["points"]] == [
        ("pool-fed", 0),
        ("pool-fed", 1),
        ("fed", 0),
        ("fed", 1),
    ]
    report = (run / "report.md").read_text()
    for r in result["points"]:
        tag = f"{r['backbone']}-z{r['noise']:g}"
        backbone = json.loads((run / "backbones" / f"{tag}.json").read_text())
        if r["noise"] == 0:  # the comparison's own federation and readout
            assert backbone["reused_from"] == str(comparison) and r["epsilon"] is None and r["psnr_gap"] is None
        else:
            calibration = json.loads((run / "calibration" / f"{r['backbone']}.json").read_text())
            assert r["clip_norm"] == calibration["clip_norm"] == statistics.median(calibration["norms"]) > 0
            # round 1 of the comparison's own federation, read from its round log, not run again
            assert calibration["round_1_of"] == str(comparison / "runs" / r["backbone"])
            assert not (run / "calibration" / r["backbone"]).exists()
            assert r["epsilon_per_round"] == pytest.approx(google_epsilons(1.0, 2), rel=1e-9)  # tiny: 2 rounds
            lines = [json.loads(s) for s in (run / "runs" / tag / "metrics.jsonl").read_text().splitlines()[1:]]
            assert all(c["update_norm"] <= r["clip_norm"] * 1.001 for ln in lines for c in ln["clients"])
            assert -60 < r["psnr_gap"]["difference"] < 60 and r["strict_gap"]["objects"] == r["objects"]
        for s, a in r["attack"].items():
            assert 0 <= a["low"] <= a["high"] <= 1 and 0 <= a["auc"] <= 1, (tag, s)
        assert r["attack"]["all"]["members"]["images"] == 4 * r["attack"]["prism-simple"]["members"]["images"]
        clip = "-" if r["clip_norm"] is None else format(r["clip_norm"], ".3g")
        assert f"| {r['backbone']} | {r['noise']:g} | {clip} |" in report and f"{r['psnr']:.2f}" in report
    assert (run / "privacy.png").exists() and "Ours from: `privacy.json`" in report
    capsys.readouterr()
    assert fedgrasp([*args, "--resume"]) == 0  # every stage done: the same results
    assert json.loads((run / "privacy.json").read_text()) == result


def test_round_one_norms_come_from_a_round_log_only_where_it_recorded_them(tmp_path):
    from shared.studies.privacy import accepted_norms

    def line(r, clients):
        return json.dumps({"round": r, "clients": clients})

    log = tmp_path / "metrics.jsonl"
    log.write_text(
        "\n".join(
            [
                line(0, []),
                line(
                    1,
                    [
                        {"status": "accepted", "update_norm": 2.0},
                        {"status": "dropped", "update_norm": 9.0},
                        {"status": "accepted", "update_norm": 1.0},
                    ],
                ),
                line(2, [{"status": "accepted", "update_norm": 5.0}]),
            ]
        )  # fmt: skip
    )
    assert accepted_norms(log) == [2.0, 1.0]  # round 1's accepted sites, in order
    log.write_text(line(0, []) + "\n" + line(1, [{"status": "accepted"}]) + "\n")  # a log from before the norms
    assert accepted_norms(log) == [] and accepted_norms(tmp_path / "none.jsonl") == []
