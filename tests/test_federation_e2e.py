"""The federation through Flower's real engine on 127.0.0.1: a server and two client processes."""

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from process_table import alive, port_free, servers_children
from safetensors.numpy import load_file
from timm_checkpoint import write_timm_checkpoint

from client.threads import machine_cores
from shared.federation.file import site_sampling_seed
from shared.federation.packing import Layout
from shared.federation.transport import spare_loopback_port

BIN = Path(sys.executable).parent


def start_clients(tmp_path, port, n=2, record=None, data_seeds=None, site_index=None, site_args=None, faults=None):
    """n prism-simple sites (data seeds 0..n-1 unless given) as real `client` processes; `record` keeps
    copies of their replies; `site_index` (one per site, None: the server's) goes to --site-index;
    `site_args` (one list per site) are further options; `faults` (one per site) what client/faults.py
    makes that site do."""
    site_args = site_args or [[]] * n
    faults = faults or [""] * n
    fault_env = [" ".join(w for w in (f, f"record={record}" if record else "") if w) for f in faults]
    data_seeds = data_seeds or list(range(n))
    site_index = site_index or [None] * n
    return [
        subprocess.Popen(
            [
                str(BIN / "client"),
                "--scenario",
                "prism-simple",
                *(["--site-index", str(site_index[k])] if site_index[k] is not None else []),
                "--seed",
                str(data_seeds[k]),
                "--superlink",
                f"127.0.0.1:{port}",
                "--data-dir",
                str(tmp_path / f"site{k}"),
                "--port",
                str(spare_loopback_port()),
                *site_args[k],
            ],
            env={**os.environ, "FEDGRASP_TEST_FAULTS": fault_env[k]},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for k in range(n)
    ]


def stop(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()


def start_server(tmp_path, port, min_clients=2, extra=(), **popen):
    """`server` on a 2-site, 2-round tiny federation with `min_clients`; run directory tmp_path/run."""
    fed = tmp_path / "two.toml"
    fed.write_text(
        f'preset = "tiny"\nrounds = 2\nclients = 2\nmin_clients = {min_clients}\nround_timeout = 600\neval_every = 0\n'
    )
    return subprocess.Popen(
        [
            str(BIN / "server"),
            "--federation",
            str(fed),
            "--run-dir",
            str(tmp_path / "run"),
            "--port",
            str(port),
            *extra,
        ],
        **popen,
    )


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_sites_two_rounds(tmp_path):
    """Two sites holding the same data (as pool-fed's do): independent sampling, a true average."""
    port = spare_loopback_port()
    run_dir, record = tmp_path / "run", tmp_path / "updates"
    vit = write_timm_checkpoint(tmp_path / "vit.safetensors")
    server = start_server(
        tmp_path, port, extra=["--vit-weights", str(vit)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    clients = start_clients(tmp_path, port, record=record, data_seeds=[0, 0], site_index=[7, None])
    try:
        out, _ = server.communicate(timeout=840)
    finally:
        stop(clients)
    assert server.returncode == 0, out[-3000:]
    assert sorted(p.name for p in (run_dir / "rounds").glob("*.safetensors")) == [
        "round-0000.safetensors",
        "round-0001.safetensors",
        "round-0002.safetensors",
    ]
    # the initial weights hold the pretrained ViT, and every round's sidecar says where it came from
    start = load_file(run_dir / "rounds" / "round-0000.safetensors")
    pretrained = load_file(vit)
    assert np.array_equal(start["encoder.vit.blocks.0.attn.qkv.weight"], pretrained["blocks.0.attn.qkv.weight"])
    for n in (0, 2):
        sidecar = json.loads((run_dir / "rounds" / f"round-{n:04d}.json").read_text())
        assert sidecar["vit_pretrained"] and sidecar["vit_weights"] == str(vit.resolve())
        assert sidecar["vit_sha256"] == hashlib.sha256(vit.read_bytes()).hexdigest()
    lines = [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2]
    for ln in lines[1:]:
        assert len(ln["clients"]) == 2 and all(
            c["status"] == "accepted" and c["metrics"]["num-examples"] > 0 for c in ln["clients"]
        )
        assert ln["bytes_received"] > 0 and ln["bytes_sent"] > 0
        # on the wire (the proxy's count): each site pushed its whole weights, and pulled the global ones
        assert 2 * ln["bytes_received"] > ln["wire"]["pushed"] >= ln["bytes_received"]
        assert ln["wire"]["pulled"] >= ln["bytes_sent"]
    # same data, but each site's own sampling seed (site 7 by --site-index, the other numbered by the server)
    data = [sorted((tmp_path / f"site{k}").rglob("*.mcap")) for k in (0, 1)]
    assert data[0] and [p.read_bytes() for p in data[0]] == [p.read_bytes() for p in data[1]]
    first = [c["metrics"] for c in lines[1]["clients"]]  # each site's own report, nested under the log's fields
    assert sorted(c["site-index"] for c in first) in ([0, 7], [1, 7])
    seeds = {c["sampling-seed"] for c in first}
    assert len(seeds) == 2 and all(c["sampling-seed"] == site_sampling_seed(0, c["site-index"]) for c in first)
    assert first[0]["loss"] != first[1]["loss"]
    # the two co-located sites share the cores; a round's training splits into set-up and steps
    for c in first:
        assert c["threads"] == max(1, machine_cores() // 2)
        assert 0 < c["step-seconds"] <= c["train-seconds"] <= c["client-seconds"]
    averaged = load_file(run_dir / "rounds" / "round-0001.safetensors")
    layout = Layout.of(averaged)  # the replies as sent: packed (shared.federation.packing)
    round1 = [layout.unpack(load_file(p)) for p in sorted(record.glob("round-0001-*.safetensors"))]
    floats = [k for k, v in averaged.items() if np.issubdtype(v.dtype, np.floating)]
    assert len(round1) == 2 and any(not np.array_equal(round1[0][k], round1[1][k]) for k in floats)
    for update in round1:
        assert any(not np.allclose(averaged[k], update[k], rtol=0, atol=1e-7) for k in floats)
    # the final weights are the example-weighted mean of what the two sites returned in round 2
    sent = [
        (layout.unpack(load_file(p)), json.loads(p.with_suffix(".json").read_text())["num-examples"])
        for p in sorted(record.glob("round-0002-*.safetensors"))
    ]
    assert len(sent) == 2
    final = load_file(run_dir / "rounds" / "round-0002.safetensors")
    total = sum(n for _, n in sent)
    for key, value in final.items():
        expected = sum(w[key].astype(np.float64) * n / total for w, n in sent)
        if np.issubdtype(value.dtype, np.floating):
            assert np.allclose(value, expected, atol=1e-6), key
        else:
            assert value == np.rint(expected), key
    # a site's images never travel: the run directory holds weights, metrics and Flower's state only
    assert not list(run_dir.rglob("*.mcap"))


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_hard_kill_after_round_1_then_resume_completes(tmp_path):
    """SIGKILL the server once round 1 is checkpointed: nothing it started survives, its port is
    free; with a stale temporary and a torn metrics line added (a kill mid-write), `--resume`
    completes round 2 with the same sites and leaves a clean run directory."""
    port = spare_loopback_port()
    run_dir = tmp_path / "run"
    clients = start_clients(tmp_path, port)
    try:
        server = start_server(tmp_path, port, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 600
        while not (run_dir / "rounds" / "round-0001.json").exists() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert (run_dir / "rounds" / "round-0001.json").exists()
        children = servers_children(run_dir)
        killed_at = time.monotonic()
        server.kill()
        assert server.wait(timeout=60) == -9
        while any(alive(pid) for pid in children) and time.monotonic() < killed_at + 30:
            time.sleep(0.2)
        assert not [pid for pid in children if alive(pid)] and port_free(port)
        orphans_gone = time.monotonic() - killed_at
        assert not (run_dir / "rounds" / "round-0002.json").exists()
        (run_dir / "rounds" / ".round-0002.safetensors.k1ll.tmp").write_bytes(b"\0" * 64)
        with open(run_dir / "metrics.jsonl", "a") as f:
            f.write('{"round": 2, "clients": [{"no')
        resumed = subprocess.run(
            [str(BIN / "server"), "--resume", str(run_dir), "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=700,
        )
        recovered = time.monotonic() - killed_at
    finally:
        stop(clients)
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-2000:]
    assert "removed 1 unfinished file(s) and 1 metrics line(s)" in resumed.stderr
    rounds = [json.loads(s)["round"] for s in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rounds == [0, 1, 2]
    assert json.loads((run_dir / "rounds" / "round-0002.json").read_text())["round"] == 2
    print(f"\nhard kill: children gone {orphans_gone:.1f} s after SIGKILL; round 2 done {recovered:.0f} s after it")
    assert not list(run_dir.rglob(".*.tmp"))  # no torn checkpoint left behind


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_site_killed_mid_round_the_run_completes_with_the_rest(tmp_path):
    port = spare_loopback_port()
    run_dir = tmp_path / "run"
    clients = start_clients(tmp_path, port)
    try:  # policy: 2 sites expected, a round may aggregate 1
        server = start_server(
            tmp_path, port, min_clients=1, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        deadline = time.monotonic() + 400
        while not list((tmp_path / "site1").glob("*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.2)  # site 1 renders its data inside round 1's ClientApp: it is mid-round now
        assert list((tmp_path / "site1").glob("*.mcap"))
        victim = clients[1]
        subprocess.run(["pkill", "-KILL", "-f", "--", str(tmp_path / "site1")])  # the client and its SuperNode
        victim.wait(timeout=30)
        out, _ = server.communicate(timeout=700)
    finally:
        stop(clients)
    assert server.returncode == 0, out[-3000:]
    lines = [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2]
    first = {c["status"] for c in lines[1]["clients"]}
    assert "accepted" in first and len([c for c in lines[1]["clients"] if c["status"] == "accepted"]) == 1
    assert len(lines[2]["clients"]) == 1
    assert sorted(p.name for p in (run_dir / "rounds").glob("round-*.safetensors"))[-1] == "round-0002.safetensors"
    assert not list(run_dir.rglob(".*.tmp"))


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_nan_update_rejected_and_silent_site_dropped_at_the_round_timeout(tmp_path):
    port = spare_loopback_port()
    fed = tmp_path / "three.toml"
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 3\nmin_clients = 1\nround_timeout = 45\neval_every = 0\n')
    clients = start_clients(tmp_path, port, n=3, data_seeds=[0, 0, 0], faults=["", "nan", "hang"])
    try:
        start = time.monotonic()
        server = subprocess.run(
            [
                str(BIN / "server"),
                "--federation",
                str(fed),
                "--run-dir",
                str(tmp_path / "run"),
                "--port",
                str(port),
            ],
            capture_output=True,
            text=True,
            timeout=700,
        )
        took = time.monotonic() - start
    finally:
        stop(clients)
    assert server.returncode == 0, server.stdout[-2000:] + server.stderr[-2000:]
    line = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()][-1]
    status = sorted(c["status"] for c in line["clients"])
    assert status == ["accepted", "no reply", "rejected"], line["clients"]
    assert "not finite" in next(c["reason"] for c in line["clients"] if c["status"] == "rejected")
    assert line["round_seconds"] >= 45 and took < 400  # the round waited for its timeout, then went on
    weights = load_file(tmp_path / "run" / "rounds" / "round-0001.safetensors")
    assert all(np.all(np.isfinite(v)) for v in weights.values() if np.issubdtype(v.dtype, np.floating))
