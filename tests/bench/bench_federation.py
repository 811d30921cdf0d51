"""Federation round overhead on loopback (`make bench`): how much of a round is not local training.

overhead = (round wall time - slowest client's local training time) / round wall time, per
round, at tiny and small, with two sites; bytes moved per round against 2 x model size x clients.
A second table splits each round along the last site to reply, from wall-clock stamps the server
and the ClientApp record (one machine, one clock; the process start comes from /proc and is
good to about a second; a warm ClientApp's is its fork from the site's forkserver).
A third sets a round's fixed cost (round wall time minus the slowest site's training seconds) and
rounds per hour side by side, in the same run: the sites as before their warm start
(`FEDGRASP_COLD_CLIENTAPP=1`: flwr-clientapp cold per message, Flower's own waits) and as they run
now (client/forkserver.py, client/pinned_flower.py); `test_clientapp_start` times the replaced part
alone, `flwr-clientapp --help` cold and warm.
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
ROUND_PLAN = [("tiny", 1)] if benchkit.SMOKE else [("tiny", 4), ("small", 3)]
SECURE_ROUNDS = 2 if benchkit.SMOKE else 4  # the secure-aggregation runs' rounds (the first is not counted)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def federate(tmp: Path, preset: str, rounds: int, extra: str = "", cold: bool = False) -> list[dict]:
    """A two-site federation of `rounds` rounds (federation-file lines `extra` added; `cold`: the sites
    as before their warm start): its metrics lines after round 0. The sites' data is rendered once
    into `tmp`, for every federation of the preset."""
    base = tmp
    label = "-".join(part for part in (extra.split("=")[0].strip(), "cold" if cold else "") if part)
    if label:  # beside the plain run's files
        tmp = tmp / label
        tmp.mkdir(parents=True, exist_ok=True)
    fed = tmp / f"{preset}.toml"
    fed.write_text(
        f'preset = "{preset}"\nrounds = {rounds}\nclients = 2\nmin_clients = 2\nround_timeout = 3600\neval_every = 0\n'
        + extra
    )
    port = free_port()
    sites = [base / f"{preset}-site{k}" for k in range(2)]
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
            # client/faults.py: the reply's wall-clock stamps; client/cli.py: the site's path as before
            env={**os.environ, "FEDGRASP_TEST_FAULTS": "stamps", "FEDGRASP_COLD_CLIENTAPP": "1" if cold else "0"},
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
    before = federate(tmp_path, preset, rounds, cold=True)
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
    table += "\n" + before_after(preset, before, lines)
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
            # the SuperNode's idle pull and its task (made before it fetches the message's objects), the SuperExec's
            # poll, the launcher, the fork
            c["process-started-at"] - t0,
            # flwr-clientapp: the message's objects still arriving from the server, the FAB, the app (no torch)
            c["entered-at"] - c["process-started-at"],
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


def fixed_cost(lines: list[dict]) -> tuple[int, float, float, float]:
    """(rounds counted, mean round s, mean slowest site's training s, mean fixed s) over the rounds
    after the first (its model build and first data load are once per federation), all in a 1-round run."""
    counted = lines[1:] or lines
    wall = [ln["round_seconds"] for ln in counted]
    train = [max(c["metrics"]["train-seconds"] for c in ln["clients"]) for ln in counted]
    n = len(counted)
    return n, sum(wall) / n, sum(train) / n, sum(w - t for w, t in zip(wall, train, strict=True)) / n


def before_after(preset: str, before: list[dict], after: list[dict]) -> str:
    """A round's fixed cost and rounds per hour, the sites as before their warm start and now."""
    rows = []
    for name, lines in (("before (cold flwr-clientapp, Flower's waits)", before), ("after (warm start)", after)):
        n, wall, train, fixed = fixed_cost(lines)
        rows.append(f"| {preset} | {name} | {n} | {wall:.1f} | {train:.1f} | **{fixed:.1f}** | {3600 / wall:.0f} |")
    gain = fixed_cost(before)[3] - fixed_cost(after)[3]
    return "\n".join(
        [
            f"\n### {preset}: a round's fixed cost before and after the warm start (same run, one after the other; "
            f"load average {benchkit.load_average()})",
            "| preset | sites | rounds counted | round s | slowest site's training s | fixed s | rounds per hour |",
            "|---|---|---:|---:|---:|---:|---:|",
            *rows,
            f"\nfixed cost saved per round: {gain:.1f} s",
        ]
    )


def test_clientapp_start(tmp_path):
    """The part replaced, alone: `flwr-clientapp --help` (Flower's parser, no federation) through the
    site's guard, cold and from a forkserver, alternately; median seconds until it exits."""
    import statistics
    import time

    from client.forkserver import forkserver
    from client.pinned_flower import CLIENTAPP_IMPORTS, COMMAND, MAIN, guard_folder

    repeats = 2 if benchkit.SMOKE else 7
    times: dict[str, list[float]] = {"cold": [], "warm": []}
    with forkserver(MAIN, CLIENTAPP_IMPORTS, dict(os.environ)) as folder:
        guards = {"cold": guard_folder(tmp_path / "cold"), "warm": guard_folder(tmp_path / "warm", folder)}
        for _ in range(repeats):
            for name, guard in guards.items():
                start = time.perf_counter()
                subprocess.run([str(guard / COMMAND), "--help"], check=True, stdout=subprocess.DEVNULL)
                times[name].append(time.perf_counter() - start)
    cold, warm = (statistics.median(times[k]) for k in ("cold", "warm"))
    table = "\n".join(
        [
            f"\n### flwr-clientapp started cold and warm, median of {repeats} (load average {benchkit.load_average()})",
            "| command | cold s | warm s | ratio |",
            "|---|---:|---:|---:|",
            f"| flwr-clientapp --help | {cold:.2f} | {warm:.2f} | {cold / warm:.1f} |",
        ]
    )
    print(table)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "federation.md", "a") as f:
        f.write(table + "\n")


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
