"""Federation round overhead on loopback (`make bench`): how much of a round is not local training.

overhead = (round wall time - slowest client's local training time) / round wall time, per
round, at tiny and small, with two sites; bytes moved per round against 2 x model size x clients.
A second table splits each round along the last site to reply, from wall-clock stamps the server
and the ClientApp record (one machine, one clock; the process start comes from /proc and is
good to about a second).
The figures go to stdout and to bench-results/federation.md (or $FEDGRASP_BENCH_OUT).
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import benchkit
import pytest

BIN = Path(sys.executable).parent
OUT = Path(os.environ.get("FEDGRASP_BENCH_OUT", Path(__file__).resolve().parents[2] / "bench-results"))
# (preset, rounds) of the overhead runs; a smoke run (benchkit.SMOKE): one tiny round, only to show it still runs
ROUND_PLAN = [("tiny", 1)] if benchkit.SMOKE else [("tiny", 3), ("small", 2)]
SECURE_ROUNDS = 2 if benchkit.SMOKE else 4  # the secure-aggregation runs' rounds (the first is not counted)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def federate(tmp: Path, preset: str, rounds: int, extra: str = "") -> list[dict]:
    """A two-site federation of `rounds` rounds (federation-file lines `extra` added): its metrics lines
    after round 0."""
    if extra:  # beside the plain run's files
        tmp = tmp / extra.split("=")[0].strip()
        tmp.mkdir(parents=True, exist_ok=True)
    fed = tmp / f"{preset}.toml"
    fed.write_text(
        f'preset = "{preset}"\nrounds = {rounds}\nclients = 2\nmin_clients = 2\nround_timeout = 3600\neval_every = 0\n'
        + extra
    )
    port = free_port()
    sites = [tmp / f"{preset}-site{k}" for k in range(2)]
    for k, site in enumerate(sites):  # render the sites' data up front: rounds then time training, not rendering
        subprocess.run(
            [
                str(BIN / "python"),
                "-c",
                "import sys; from scenarios.site_data import site_datasets; "
                "from shared.config.presets import get_preset; "
                f"site_datasets('prism-simple', get_preset('{preset}'), {k}, '{site}')",
            ],
            check=True,
        )
    clients = [
        subprocess.Popen(
            [
                str(BIN / "client"),
                "--scenario",
                "prism-simple",
                "--seed",
                str(k),
                "--superlink",
                f"127.0.0.1:{port}",
                "--data-dir",
                str(site),
                "--port",
                str(free_port()),
            ],
            env={**os.environ, "FEDGRASP_TEST_FAULTS": "stamps"},  # client/faults.py: the reply's wall-clock stamps
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for k, site in enumerate(sites)
    ]
    try:
        r = subprocess.run(
            [
                str(BIN / "server"),
                "--federation",
                str(fed),
                "--run-dir",
                str(tmp / f"{preset}-run"),
                "--port",
                str(port),
            ],
            capture_output=True,
            text=True,
            timeout=3000,
        )
    finally:
        for c in clients:
            c.terminate()
        for c in clients:
            c.wait(timeout=60)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return [json.loads(s) for s in (tmp / f"{preset}-run" / "metrics.jsonl").read_text().splitlines()][1:]


@pytest.mark.parametrize("preset, rounds", ROUND_PLAN)
def test_round_overhead(tmp_path, preset, rounds):
    lines = federate(tmp_path, preset, rounds)
    rows = []
    for ln in lines:
        train = max(
            c["metrics"]["step-seconds"] for c in ln["clients"]
        )  # training steps only: set-up counts as overhead
        client = max(c["metrics"]["client-seconds"] for c in ln["clients"])
        wall = ln["round_seconds"]
        model_bytes = ln["bytes_received"] / len(ln["clients"])
        ideal = 2 * model_bytes * len(ln["clients"])
        moved = ln["bytes_sent"] + ln["bytes_received"]
        rows.append(
            f"| {preset} | {ln['round']} | {wall:.1f} | {train:.1f} | **{wall - train:.1f}** | {client:.1f} | {(wall - train) / wall:.1%} "
            f"| {(wall - client) / wall:.0%} | {moved / 1e6:.2f} | {ideal / 1e6:.2f} | {moved / ideal:.2f} |"
        )
    table = "\n".join(
        [
            f"\n## {preset}: 2 sites, {rounds} rounds, loopback, {os.cpu_count()} cores",
            "| preset | round | round s | slowest local training steps s | fixed cost s | slowest ClientApp s | overhead | overhead outside the ClientApp | MB moved | 2 x model x clients MB | ratio |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            *rows,
        ]
    )
    table += "\n" + breakdown(preset, lines)
    table += "\n" + step_rate(tmp_path, preset, lines)
    print(table)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "federation.md", "a") as f:
        f.write(table + "\n")


def breakdown(preset: str, lines: list[dict]) -> str:
    """Where a round's wall time goes, along the site whose reply came last."""
    rows = []
    for ln in lines:
        c = max((c["metrics"] for c in ln["clients"]), key=lambda m: m.get("left-at", 0.0))
        t0, wall = ln["started_at"], ln["round_seconds"]
        parts = [
            c["process-started-at"] - t0,  # SuperNode pull (Flower sleeps 3 s when idle) + SuperExec poll + spawn
            c["entered-at"] - c["process-started-at"],  # flwr-clientapp: interpreter, flwr, the app (no torch)
            c["client-seconds"]
            - c["step-seconds"]
            - (c["left-at"] - c["trained-at"]),  # hand-over to the worker, set-up
            c["step-seconds"],
            c["left-at"] - c["trained-at"],  # weights out of the model into the reply
            ln["replies_at"] - c["left-at"],  # reply pushed (SuperNode loop, up to 3 s) and pulled by the ServerApp
            t0 + wall - ln["replies_at"],
        ]  # validation, FedAvg, checkpoint
        rows.append(f"| {preset} | {ln['round']} | {wall:.1f} | " + " | ".join(f"{x:.1f}" for x in parts) + " |")
    return "\n".join(
        [
            f"\n### {preset}: where a round goes (seconds, last site to reply)",
            "| preset | round | round s | to ClientApp process | process start to app | set-up | training steps | reply built "
            "| reply to server | aggregate + checkpoint |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            *rows,
        ]
    )


def step_rate(tmp: Path, preset: str, lines: list[dict]) -> str:
    """A site's seconds per training step inside a round (rounds after the first) beside what the
    machine allows: as many `train-nerf` runs at once as there are sites, on the same data with
    the same thread count, their own per-step time (log lines after the first). Target: <= 1.3x."""
    from shared.config.presets import get_preset

    log_every = get_preset(preset).nerf_train.log_every
    # a few logged windows after the first (a smoke run: one)
    steps = 2 * log_every if benchkit.SMOKE else max(24, 3 * log_every)
    later = [c["metrics"] for ln in lines[1:] for c in ln["clients"]] or [
        c["metrics"] for ln in lines for c in ln["clients"]
    ]
    in_round = sum(c["step-seconds"] for c in later) / sum(c["steps"] for c in later)
    threads, sites = later[0]["threads"], len(lines[0]["clients"])
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    runs = []
    for k in range(sites):
        data = next((tmp / f"{preset}-site{k}").glob("*.mcap"))
        cmd = [str(BIN / "fedgrasp"), "train-nerf", "--data", str(data), "--views", "1", "--preset", preset]
        cmd += ["--steps", str(steps), "--run-dir", str(tmp / f"{preset}-local{k}")]
        runs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    assert all(r.wait(timeout=3000) == 0 for r in runs)
    local = []
    for k in range(sites):
        logged = [json.loads(s) for s in (tmp / f"{preset}-local{k}" / "metrics.jsonl").read_text().splitlines()][1:]
        local += [x["data_seconds"] + x["compute_seconds"] for x in logged]
    alone = sum(local) / len(local)
    return "\n".join(
        [
            f"\n### {preset}: seconds per training step, {sites} sites x {threads} thread(s) on {os.cpu_count()} cores",
            "| preset | in a round | train-nerf, as many at once | ratio (target <= 1.3) |",
            "|---|---:|---:|---:|",
            f"| {preset} | {in_round:.3f} | {alone:.3f} | {in_round / alone:.2f} |",
        ]
    )


def test_secure_aggregation_cost(tmp_path):
    """SecAgg+ (server/secure.py) against the plain FedAvg round, same sites, same data, one run:
    seconds per round after the first (a round's wall, from the server's configure to its
    aggregate; the first round includes rendering-free set-up and the sites' first model build)."""
    import statistics

    plain = federate(tmp_path, "tiny", SECURE_ROUNDS)
    secure = federate(tmp_path, "tiny", SECURE_ROUNDS, "secure_aggregation = true\n")
    per = {
        name: statistics.median(ln["round_seconds"] for ln in lines[1:])
        for name, lines in (("plain", plain), ("secure", secure))
    }
    table = "\n".join(
        [
            f"\n### tiny: secure aggregation (SecAgg+) against plain FedAvg, 2 sites, median of rounds 2-{SECURE_ROUNDS}",
            "| aggregation | round s | ratio |",
            "|---|---:|---:|",
            f"| plain FedAvg | {per['plain']:.1f} | 1.00 |",
            f"| SecAgg+ | {per['secure']:.1f} | {per['secure'] / per['plain']:.2f} |",
        ]
    )
    print(table)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "federation.md", "a") as f:
        f.write(table + "\n")
    assert all(ln.get("secure") for ln in secure) and not any(ln.get("secure") for ln in plain)
