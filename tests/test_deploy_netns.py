"""Separate machines, simulated: each host is a network namespace on one bridge (10.77.0.0/24).

One federation run, TLS and SuperNode authentication on: the server on 10.77.0.1, sites a and b,
and site c whose network goes down once it is working on round 1 (a site that never answers).
While that run goes, a site with an unregistered key and a site without the federation's CA try
to join and must give up quickly. Needs root and `ip netns`; skipped with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from test_deploy import server_tls_args

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
SERVER_IP, PORT = "10.77.0.1", 9092


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@dataclass
class Lan:
    """Network namespaces joined by a bridge that lives in a namespace of its own (the host's network is untouched)."""

    tag: str
    hosts: dict[str, str] = field(default_factory=dict)  # name -> namespace
    procs: list[subprocess.Popen] = field(default_factory=list)

    @property
    def switch(self) -> str:
        return f"{self.tag}-sw"

    def open(self) -> None:
        ip("netns", "add", self.switch)
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")

    def add_host(self, name: str, address: str) -> None:
        ns = f"{self.tag}-{name}"
        ip("netns", "add", ns)
        self.hosts[name] = ns
        port = f"p{len(self.hosts)}"
        ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port, "netns", self.switch)
        ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
        ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")
        ip("-n", ns, "link", "set", "lo", "up")

    def cut(self, name: str) -> None:
        """The host's cable is pulled: it neither sends nor receives anything from now on."""
        ip("-n", self.hosts[name], "link", "set", "eth0", "down")

    def run(self, name: str, argv: list[str], log: Path) -> subprocess.Popen:
        env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.hosts[name], *argv],
            stdout=open(log, "wb"),
            stderr=subprocess.STDOUT,
            env=env,
            cwd=REPO,
        )
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:  # our commands stop what they started on SIGTERM
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=40)
            except subprocess.TimeoutExpired:
                proc.kill()
        for ns in [*self.hosts.values(), self.switch]:
            left = ip("netns", "pids", ns, check=False).stdout.split()
            for pid in left:  # anything still running inside our own namespaces
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            ip("netns", "del", ns, check=False)


def make_lan(tag: str, hosts: list[str]) -> Lan:
    """The bridge and one host per name, at 10.77.0.1, .2, ... in that order."""
    if shutil.which("ip") is None:
        pytest.skip("network namespaces cannot be created: no `ip` command (iproute2)")
    probe = ip("netns", "add", f"{tag}-probe", check=False)
    if probe.returncode != 0:
        pytest.skip(f"network namespaces cannot be created here: {probe.stderr.strip()}")
    ip("netns", "del", f"{tag}-probe", check=False)
    lan = Lan(tag)
    try:
        lan.open()
        for k, name in enumerate(hosts):
            lan.add_host(name, f"10.77.0.{k + 1}")
    except subprocess.CalledProcessError as e:
        lan.close()
        pytest.skip(f"namespaces joined by veth pairs and a bridge cannot be set up here: {e.stderr.strip()}")
    return lan


def certs(out: Path, *args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "deploy.certs", "--out", str(out), *args], cwd=REPO, check=True, capture_output=True
    )


def client_argv(name: str, tmp: Path, ca: Path, key: Path) -> list[str]:
    return [
        str(BIN / "client"),
        "--scenario",
        "prism-simple",
        "--seed",
        str(ord(name[-1]) % 7),
        "--superlink",
        f"{SERVER_IP}:{PORT}",
        "--data-dir",
        str(tmp / f"data-{name}"),
        "--tls-ca",
        str(ca),
        "--site-key",
        str(key),
    ]


def watch_and_cut(lan: Lan, name: str, data_dir: Path, stop: threading.Event, cut_at: list[float]) -> None:
    """Cut the site's network as soon as it is at work on round 1 (its ClientApp renders its data)."""
    while not stop.is_set():
        if list(data_dir.glob("*.mcap")):
            lan.cut(name)
            cut_at.append(time.time())
            return
        time.sleep(0.1)


@dataclass
class Federation:
    lan: Lan
    tmp: Path
    tls: Path
    server: subprocess.Popen
    started: float
    cut_at: list[float]


@pytest.fixture(scope="module")
def federation(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("netns")
    lan = make_lan(f"fg{os.getpid() % 100000}", ["server", "a", "b", "c", "intruder", "stranger"])  # server: 10.77.0.1
    stop = threading.Event()
    try:
        tls = tmp / "tls"
        certs(tls, "--san", SERVER_IP, "--site", "a", "--site", "b", "--site", "c", "--site", "unregistered")
        certs(tmp / "other-ca", "--san", SERVER_IP)  # a CA the sites do not know
        fed = tmp / "three.toml"
        fed.write_text(
            'preset = "tiny"\nrounds = 2\nclients = 3\nmin_clients = 2\nround_timeout = 300\neval_every = 0\n'
        )
        server = lan.run(
            "server",
            [
                str(BIN / "server"),
                "--federation",
                str(fed),
                "--run-dir",
                str(tmp / "run"),
                "--host",
                SERVER_IP,
                "--port",
                str(PORT),
                *server_tls_args(tls),
                *[a for s in "abc" for a in ("--site-key", str(tls / "sites" / f"{s}.pub"))],
            ],
            tmp / "server.log",
        )
        started = time.time()
        for name in "abc":
            lan.run(
                name, client_argv(name, tmp, tls / "ca.crt", tls / "sites" / f"{name}.key"), tmp / f"client-{name}.log"
            )
        cut_at: list[float] = []
        threading.Thread(target=watch_and_cut, args=(lan, "c", tmp / "data-c", stop, cut_at), daemon=True).start()
        yield Federation(lan, tmp, tls, server, started, cut_at)
    finally:
        stop.set()
        lan.close()


def give_up_within(proc: subprocess.Popen, seconds: float) -> int:
    try:
        return proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still trying to join after {seconds:.0f} s")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_site_with_an_unregistered_key_is_refused(federation):
    f = federation
    log = f.tmp / "client-intruder.log"
    argv = client_argv("intruder", f.tmp, f.tls / "ca.crt", f.tls / "sites" / "unregistered.key") + [
        "--rejoin-wait",
        "12",
    ]
    proc = f.lan.run("intruder", argv, log)
    assert give_up_within(proc, 180) == 2
    lines = log.read_text().splitlines()
    assert "the server refused this site: its key is not registered" in lines[-1]
    assert any("trying again in 5 s" in ln for ln in lines)  # a refused activation is retried for --rejoin-wait first


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_site_without_the_federations_ca_cannot_connect(federation):
    f = federation
    wrong_ca = f.lan.run(
        "stranger",
        client_argv("stranger", f.tmp, f.tmp / "other-ca" / "ca.crt", f.tls / "sites" / "a.key"),
        f.tmp / "client-stranger.log",
    )
    # Flower's own SuperNode with no CA given trusts the system's roots only: the federation's CA is not among them
    system_roots = f.lan.run(
        "stranger",
        [
            str(BIN / "flower-supernode"),
            "--superlink",
            f"{SERVER_IP}:{PORT}",
            "--auth-supernode-private-key",
            str(f.tls / "sites" / "a.key"),
            "--port",
            "9095",
        ],
        f.tmp / "supernode-stranger.log",
    )
    assert give_up_within(wrong_ca, 180) == 2
    assert "not signed by --tls-ca" in (f.tmp / "client-stranger.log").read_text().splitlines()[-1]
    assert give_up_within(system_roots, 180) != 0
    assert "CERTIFICATE_VERIFY_FAILED" in (f.tmp / "supernode-stranger.log").read_text()


PROBE = """
import json, ssl, sys, httpx
ca, base = sys.argv[1], sys.argv[2]
out = {}
with httpx.Client(verify=ssl.create_default_context(cafile=ca), timeout=10) as c:
    for path in ("/v1/control/list-runs", "/v1/control/start-run", "/v1/fleet/../control/list-runs"):
        r = c.post(base + path, content=b"")
        out[path] = [r.status_code, "x-fedgrasp-proxy" in r.headers]
print(json.dumps(out))
"""


def wait_for(path: Path, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        if time.monotonic() > deadline:
            pytest.fail(f"{path} did not appear within {seconds:.0f} s")
        time.sleep(0.5)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_control_api_refused_from_another_host(federation):
    """From another namespace: the Control API through the sites' port gets the proxy's 403, Flower's
    own CLI aimed there lists no runs, and the SuperLink's own port is not reachable at all."""
    f = federation
    wait_for(f.tmp / "run" / "proxy" / "nginx.pid", 300)
    probe = f.lan.run(
        "stranger",
        [sys.executable, "-c", PROBE, str(f.tls / "ca.crt"), f"https://{SERVER_IP}:{PORT}"],
        f.tmp / "probe.log",
    )
    assert probe.wait(timeout=120) == 0, (f.tmp / "probe.log").read_text()
    answers = json.loads((f.tmp / "probe.log").read_text().splitlines()[-1])
    assert all(a == [403, True] for a in answers.values()), answers
    home = f.tmp / "flwr-stranger"
    home.mkdir()
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "s"\n\n[superlink.s]\naddress = "{SERVER_IP}:{PORT}"\n'
        f'root-certificates = "{f.tls / "ca.crt"}"\n'
    )
    link_port = int(
        (f.tmp / "run" / "flwr-home" / "config.toml").read_text().split('address = "127.0.0.1:')[1].split('"')[0]
    )
    listing = subprocess.run(
        ["ip", "netns", "exec", f.lan.hosts["stranger"], str(BIN / "flwr"), "ls", "s", "--format", "json"],
        env={**os.environ, "FLWR_HOME": str(home)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    answer = json.loads(listing.stdout)
    assert answer["success"] is False and "403" in answer["error-message"], answer
    reach = subprocess.run(
        ["ip", "netns", "exec", f.lan.hosts["stranger"], sys.executable, "-c",
         f"import socket; socket.create_connection(('{SERVER_IP}', {link_port}), timeout=5)"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert reach.returncode != 0 and "Connection refused" in reach.stderr, reach.stderr


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_tls_federation_across_hosts_completes_without_the_silent_site(federation):
    f = federation
    try:
        code = f.server.wait(timeout=780)
    except subprocess.TimeoutExpired:
        pytest.fail("the federation did not finish in 780 s: " + (f.tmp / "server.log").read_text()[-2000:])
    finished = time.time()
    assert code == 0, (f.tmp / "server.log").read_text()[-3000:]
    run = f.tmp / "run"
    assert "Uvicorn running on https://127.0.0.1:" in (run / "superlink.log").read_text()  # loopback only
    assert sorted(json.loads((run / "sites.json").read_text()).values()) == ["a", "b", "c"]
    lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2]
    first, second = lines[1], lines[2]
    assert f.cut_at, "site c never started round 1"
    # round 1: a and b are averaged; c was sent the round but never answered (a failed reply, or none at all)
    assert sorted(c["status"] for c in first["clients"] if c["status"] == "accepted") == ["accepted", "accepted"]
    assert all(c["status"] in ("failed", "no reply") for c in first["clients"] if c["status"] != "accepted")
    assert [c["status"] for c in second["clients"]] == ["accepted", "accepted"]
    assert (run / "rounds" / "round-0002.safetensors").is_file() and not list(run.rglob(".*.tmp"))
    print(
        f"\nnetns federation: {finished - f.started:.0f} s in all; round 1 {first['round_seconds']:.0f} s "
        f"(c cut {f.cut_at[0] - first['started_at']:.0f} s into it, {len(first['clients'])} replies), "
        f"round 2 {second['round_seconds']:.0f} s"
    )
