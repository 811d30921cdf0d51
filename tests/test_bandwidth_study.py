"""`fedgrasp study bandwidth` at tiny on a tiny comparison (`check_tiny_bandwidth_from`, run by
tests/test_compare.py's end-to-end comparison): `none` is the comparison's fed, its bytes measured on
a one-round federation; the low-rank point a real federation whose sites pushed what the codec's
sizes say, far less than the whole weights; every cell of the report from bandwidth.json."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.numpy import load_file

from shared.commands import main as fedgrasp
from shared.federation.codec import lowrank_sizes
from shared.federation.packing import Layout


def check_tiny_bandwidth_from(comparison: Path, run: Path, vit: Path, ycb_root: Path, capsys) -> None:
    args = ["study", "bandwidth", "--preset", "tiny", "--run-dir", str(run), "--vit-weights", str(vit)]
    args += ["--ycb-root", str(ycb_root), "--data-from", str(comparison)]
    assert fedgrasp(args) == 0
    result = json.loads((run / "bandwidth.json").read_text())
    none, low = result["points"]
    assert (none["codec"], low["codec"]) == ("none", "lowrank:2+fp16")
    assert json.loads((run / "backbones" / "fed-none.json").read_text())["reused_from"] == str(comparison)
    # the comparison's own fed, whose proxy counted its bytes: read from its round log, not run again
    assert none["wire"]["measured_on"] == str(comparison / "runs" / "fed") and none["wire"]["rounds"] == 2
    assert low["wire"]["rounds"] == 2 and not (run / "runs" / "fed-none-wire").exists()
    layout = Layout.of(load_file(json.loads((comparison / "backbones" / "fed.json").read_text())["checkpoint"]))
    floats = [e for e in layout.entries if e.dtype == "float32"]
    whole, factors = 4 * sum(e.size for e in floats), 2 * sum(lowrank_sizes([e.shape for e in floats], 2).values())
    assert whole < none["pushed_per_site"] < 1.1 * whole  # the whole float32 weights, and the framing
    assert factors < low["pushed_per_site"] < factors + 0.1 * whole and low["bytes_ratio"] < 0.25
    report = (run / "report.md").read_text()
    for r in result["points"]:
        assert (
            f"| `{r['codec']}` | {r['pushed_per_site'] / 1e3:,.0f} KB | {r['bytes_ratio']:.3f} | {r['psnr']:.2f} |"
            in report
        )
    chosen = result["fewest_bytes_within_margin"]
    assert chosen in (None, "lowrank:2+fp16") and (chosen is None) == (low["psnr_gap"]["low90"] <= -0.5)
    assert (run / "bandwidth.png").exists()
    capsys.readouterr()
    assert fedgrasp([*args, "--resume"]) == 0
    assert json.loads((run / "bandwidth.json").read_text()) == result


def test_bytes_come_from_a_round_log_only_where_the_proxy_counted_them(tmp_path):
    from shared.studies.bandwidth import counted_rounds

    log = tmp_path / "metrics.jsonl"
    rows = [{"round": 0, "wire": {"pushed": 1}}, {"round": 1, "wire": {"pushed": 10}}, {"round": 2}]
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert counted_rounds(log) == [rows[1]]  # round 0 (the start) and uncounted rounds left out
    assert counted_rounds(tmp_path / "none.jsonl") == []
