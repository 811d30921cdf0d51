"""`fedgrasp compare --preset tiny` end to end: three backbones, the report, every number traceable."""

import hashlib
import json
import re

import pytest
from report_check import check_intervals, check_report
from test_bandwidth_study import check_tiny_bandwidth_from
from test_convergence import check_tiny_convergence_from
from test_privacy_study import check_tiny_privacy_from
from timm_checkpoint import write_timm_checkpoint

from shared.commands import main as fedgrasp
from shared.config.scenario_names import SCENARIOS
from shared.studies.comparison.compare_report import BASELINE_LABELS
from shared.studies.reference import BACKBONES, TABLES


@pytest.mark.slow
@pytest.mark.timeout(3000)  # with the convergence, privacy and bandwidth studies on it
def test_tiny_comparison_end_to_end(tmp_path, ycb_server, capsys, monkeypatch):
    """On a machine without the YCB objects: the comparison fetches them (from the local server
    that `ycb_server` names in $FEDGRASP_YCB_URL) before its data stage, then runs on them."""
    run, vit = tmp_path / "cmp", write_timm_checkpoint(tmp_path / "vit.safetensors")
    monkeypatch.setenv("FEDGRASP_YCB_ROOT", str(tmp_path / "no-ycb-yet"))
    args = ["compare", "--preset", "tiny", "--run-dir", str(run), "--vit-weights", str(vit)]
    assert fedgrasp(args) == 0
    printed, err = capsys.readouterr()
    assert "fetching them from http://127.0.0.1" in err and len(list((tmp_path / "no-ycb-yet").glob("Ycb*"))) == 16
    sha = hashlib.sha256(vit.read_bytes()).hexdigest()
    for b in BACKBONES:
        backbone = json.loads((run / "backbones" / f"{b}.json").read_text())
        assert (run / "grasp" / b / "model.safetensors").exists() and backbone["checkpoint"].endswith(".safetensors")
        assert backbone["views"] == 1  # thesis 5.1 compares 1-view backbones
        sidecar = json.loads(open(backbone["checkpoint"].replace(".safetensors", ".json")).read())
        assert sidecar["views"] == 1 and sidecar["vit_sha256"] == sha  # every path started from the given ViT
        grasp = json.loads((run / "grasp" / b / "model.json").read_text())
        assert (grasp["variant"], grasp["views"]) == ("dgrasp", 1)
        settings = json.loads((run / "grasp" / f"{b}-eval.json").read_text())["settings"]
        assert settings["policy_name"] == "mvnerf-dgrasp-1v" and settings["policy"]["steps"] == 29
        assert settings["policy"]["candidates"] == 32 and settings["repeats"] == 1
    assert json.loads((run / "backbones" / "fed.json").read_text())["sites"] == 4
    # pool-fed: two sites with the same data, each its own sampling seed, so their round-1 updates differ
    round1 = [json.loads(s) for s in (run / "runs" / "pool-fed" / "metrics.jsonl").read_text().splitlines()][1]
    clients = round1["clients"]
    sites = [c["metrics"] for c in clients]
    assert sorted(m["site-index"] for m in sites) == [0, 1] and sites[0]["loss"] != sites[1]["loss"]
    report = (run / "report.md").read_text()
    started = f"`vit.safetensors` (sha256 {sha[:12]})"
    assert all(f"{m}: {started}" in report for m in (*BACKBONES, "base"))  # read from each model's sidecar
    for number, metric, _ in TABLES:
        assert f"Table {number}" in report and f"Table {number}" in printed
    # every "ours" cell is filled, and equals the JSON file named under its table
    for number, metric, _ in TABLES:
        section = report.split(f"### Table {number}")[1].split("### ")[0]
        for b in BACKBONES:
            row = next(ln for ln in section.splitlines() if ln.startswith(f"| {b} | ours |"))
            cells = [c.strip() for c in row.strip("|").split("|")[2:]]
            assert len(cells) == 5 and "n/a" not in cells or metric == "lpips", (number, b, row)
            src = "nvs" if metric in ("psnr", "ssim", "lpips") else "grasp"
            assert f"{src}/{b}" in section
            data = json.loads((run / src / (f"{b}.json" if src == "nvs" else f"{b}-eval.json")).read_text())
            if metric in ("psnr", "ssim"):
                assert float(cells[-1]) == pytest.approx(data["mean"][metric], abs=0.01)
                assert float(cells[0]) == pytest.approx(data["scenarios"][SCENARIOS[0]][metric], abs=0.01)
            elif metric != "lpips":
                assert float(cells[-1]) == pytest.approx(data["mean"][metric]["mean"], abs=0.01)
        if metric in ("strict_success", "lifted_with_recovery"):  # the rows without a pretrained backbone
            for name, label in BASELINE_LABELS.items():
                row = next(ln for ln in section.splitlines() if ln.startswith(f"| {label} | ours |"))
                cells = [c.strip() for c in row.strip("|").split("|")[2:]]
                data = json.loads((run / "grasp" / f"{name}-eval.json").read_text())
                assert f"grasp/{name}-eval.json" in section and data["settings"]["repeats"] == 1
                assert float(cells[-1]) == pytest.approx(data["mean"][metric]["mean"], abs=0.01)
                assert float(cells[0]) == pytest.approx(data["scenarios"][SCENARIOS[0]][metric]["mean"], abs=0.01)
    # the same, by the report's own source lists: PSNR and SSIM of 3 backbones, both grasp tables of 6 rows
    # (LPIPS has no weights here), 5 cells each
    assert check_report(run, report) == 5 * (2 * len(BACKBONES) + 2 * (len(BACKBONES) + len(BASELINE_LABELS)))
    # each model's rate per scenario (both metrics) and the six pairs (backbones, and each against base) in
    # every scenario and over all, from the per-object outcomes the evaluations kept beside their JSON
    models = len(BACKBONES) + len(BASELINE_LABELS)
    assert check_intervals(run, report) == 2 * (models * len(SCENARIOS) + 6 * (len(SCENARIOS) + 1))
    assert all((run / "grasp" / f"{m}-eval.episodes.jsonl.gz").exists() for m in (*BACKBONES, *BASELINE_LABELS))
    scripted = json.loads((run / "grasp" / "scripted-eval.json").read_text())
    assert scripted["mean"]["lifted_with_recovery"]["mean"] > 0  # ground truth lifts something, even at tiny
    diagnosis = report.split("### Diagnosis")[1].split("### ")[0]
    for b in BACKBONES:
        d = json.loads((run / "grasp" / f"{b}-diagnosis.json").read_text())
        row = next(ln for ln in diagnosis.splitlines() if ln.startswith(f"| {b} |"))
        cells = [c.strip() for c in row.strip("|").split("|")[1:]]
        assert cells[0] == str(d["value"]["demonstrations"]) and d["value"]["demonstrations"] >= 1
        assert float(cells[-1]) == pytest.approx(d["policy"]["demonstration_start"]["mean"]["strict_success"]["mean"])
    curves = json.loads((run / "grasp" / "pool-curves.json").read_text())
    section = report.split("### Learning curves")[1].split("### ")[0]
    for kind, label in (("readout", "readout at step"), ("backbone", "backbone at step")):
        assert len(curves[kind]) == 1, kind  # tiny: one earlier point of each
        point = curves[kind][0]
        row = next(ln for ln in section.splitlines() if ln.startswith(f"| {label} {point['step']} "))
        assert float(row.strip("|").split("|")[-1]) == pytest.approx(point["strict_success"], abs=0.01)
    assert "not meaningful science" in report and "`mvnerf-dgrasp-1v`" in report
    real = report.split("### Table 5.6")[1].split("## ")[0]
    assert "Not reproducible in simulation" in real and "| pool | 71 % |" in real and "| fed | 44 % |" in real
    assert re.search(r"\| total \| \d+ \|", report)
    assert (run / "training-curves.png").exists()
    # a resume finds every stage done and rewrites the same report
    assert fedgrasp(["study", "federated", *args[1:], "--resume"]) == 0  # `compare` is `study federated`
    assert (run / "report.md").read_text() == report
    # a second comparison into the same directory without --resume is refused; so is a resume with other views
    assert fedgrasp(args) == 2
    assert fedgrasp([*args, "--resume", "--views", "3"]) == 2
    # the convergence study on this comparison, as `make convergence` runs it at small
    monkeypatch.delenv("FEDGRASP_YCB_ROOT")
    check_tiny_convergence_from(run, tmp_path / "conv", vit, tmp_path / "no-ycb-yet", capsys)
    # and the privacy study, its noise-free points the comparison's own
    check_tiny_privacy_from(run, tmp_path / "privacy", vit, tmp_path / "no-ycb-yet", capsys)
    # and the bandwidth study, its `none` the comparison's fed
    check_tiny_bandwidth_from(run, tmp_path / "bandwidth", vit, tmp_path / "no-ycb-yet", capsys)
    # grown with a prism-simple scene: every evaluation plays only it, and the report says the new size
    grow = ["study", "federated", *args[1:], "--resume", "--grasp-scenes", "2"]
    assert fedgrasp(grow) == 0
    timings = json.loads((run / "timings.json").read_text())
    for m in (*BACKBONES, *BASELINE_LABELS):
        settings = json.loads((run / "grasp" / f"{m}-eval.json").read_text())["settings"]
        assert settings["scenes"] == {s: 2 if s == "prism-simple" else 1 for s in SCENARIOS}
        assert (
            f"{m}: grasp evaluation" in timings and f"{m}: grasp evaluation, grown to 2 prism-simple scenes" in timings
        )
    grown = (run / "report.md").read_text()
    assert "2 prism-simple scene(s), 1 in each other scenario" in grown
    assert fedgrasp(["study", "federated", *args[1:], "--resume"]) == 0  # the growth holds on a resume
    assert (run / "report.md").read_text() == grown
    assert fedgrasp([*grow[:-1], "1"]) == 2  # an evaluation never drops scenes
