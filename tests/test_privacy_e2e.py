"""A real federation under central differential privacy (server/privacy.py, client/privacy.py) whose
sites send low-rank updates (shared/federation/codec.py): killed after round 1 and resumed, it
spends ε round by round exactly as dp-accounting computes it for an uninterrupted run, and stops
cleanly before the round that would pass its target; the decoded, clipped updates pass the
server's clip check, and the proxy counted far fewer bytes than the whole weights."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.numpy import load_file
from test_federation_e2e import start_clients, stop
from test_privacy import google_epsilons

from shared.federation.codec import lowrank_sizes
from shared.federation.packing import Layout
from shared.federation.transport import spare_loopback_port

BIN = Path(sys.executable).parent
Z, CLIP, CODEC = 1.0, 0.5, "lowrank:2+fp16"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_central_dp_killed_resumed_and_stopped_by_its_budget(tmp_path):
    port, run_dir = spare_loopback_port(), tmp_path / "run"
    eps = google_epsilons(Z, 3)
    fed = tmp_path / "dp.toml"
    fed.write_text(
        'preset = "tiny"\nrounds = 3\nclients = 2\nmin_clients = 2\nround_timeout = 600\neval_every = 0\n'
        f'dp = "central"\ndp_noise_multiplier = {Z}\ndp_clip_norm = {CLIP}\ncodec = "{CODEC}"\n'
    )
    target = (eps[1] + eps[2]) / 2  # room for two rounds, not three
    argv = [str(BIN / "server"), "--federation", str(fed), "--run-dir", str(run_dir), "--port", str(port)]
    clients = start_clients(tmp_path, port)
    try:
        server = subprocess.Popen(
            [*argv, "--dp-target-epsilon", str(target)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 600
        while not (run_dir / "rounds" / "round-0001.json").exists() and time.monotonic() < deadline:
            time.sleep(0.5)
        server.kill()
        server.wait(timeout=60)
        assert (run_dir / "rounds" / "round-0001.json").exists()
        resumed = subprocess.run(
            [str(BIN / "server"), "--resume", str(run_dir), "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=700,
        )
    finally:
        stop(clients)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "stopped after round 2 of 3: round 3 would take ε past dp_target_epsilon" in resumed.stderr
    lines = [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2]
    spent = [ln["privacy"]["epsilon"] for ln in lines[1:]]
    assert spent == pytest.approx(eps[:2], rel=1e-12)  # as if it had never been killed
    for ln in lines[1:]:
        assert [c["status"] for c in ln["clients"]] == ["accepted", "accepted"]  # both sites clipped
        assert ln["privacy"]["noise_std"] == pytest.approx(Z * CLIP / 2) and ln["privacy"]["sites"] == 2
        assert all(c["weight"] == 1 for c in ln["clients"])  # the equal-weight mean the noise is calibrated to
    # the low-rank factors in fp16, as the proxy counted them: well under the float32 weights of both sites
    layout = Layout.of(load_file(run_dir / "rounds" / "round-0000.safetensors"))
    shapes = [e.shape for e in layout.entries if e.dtype == "float32"]
    whole, sent = (
        4 * sum(e.size for e in layout.entries if e.dtype == "float32"),
        2 * sum(lowrank_sizes(shapes, 2).values()),
    )
    for ln in lines[1:]:
        assert 2 * sent < ln["wire"]["pushed"] < 2 * (sent + whole / 10) < 2 * whole / 4, ln["wire"]
    sidecar = json.loads((run_dir / "rounds" / "round-0002.json").read_text())
    assert len(sidecar["privacy"]["compositions"]) == 2 and not (run_dir / "rounds" / "round-0003.json").exists()
    assert json.loads((run_dir / "finished.json").read_text())["rounds"] == 2
