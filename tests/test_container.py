"""deploy/Dockerfile really built, and one tiny round run from its images on a private network.

With podman (daemonless; Debian's package, vfs storage where overlay is unavailable): build the
`server` and `client` targets, make the federation's CA, server certificate and one site key,
start the server and one prism-simple site as containers on an internal network (no route out),
TLS and SuperNode authentication on, and check the round's line in the server's metrics.

Images live in a storage of the test's own (`$FEDGRASP_CONTAINER_ROOT`, overlay: vfs, which
copies every layer, filled 40 GB of disk with these two images). The base image is
`$FEDGRASP_CONTAINER_BASE`, else `localhost/fedgrasp-base:bookworm` when present there
(`deploy/base-image.sh` builds it from Debian's packages where no registry is reachable),
else `python:3.11-slim-bookworm` from a registry. `$FEDGRASP_CONTAINER_WHEELS` (default: pip's
`find-links` folder of this machine, if any) is mounted into the build for local wheels. Skipped,
with the reason, where podman or a base image is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LOCAL_BASE = "localhost/fedgrasp-base:bookworm"
SUBNET, SERVER_IP = "10.89.77.0/24", "10.89.77.10"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]


ROOT = os.environ.get("FEDGRASP_CONTAINER_ROOT", "/var/lib/containers/fedgrasp-test")
STORE = ["--root", ROOT, "--storage-driver", "overlay"]  # vfs copies every layer: ~40 GB for these two images
PODMAN = ["podman", *STORE]  # + "--runtime runc" where crun cannot run here (`engine`)
LIMITS: list[str] = []  # + lower ulimits where raising them is not permitted (no CAP_SYS_RESOURCE)


def podman(*args: str, check: bool = True, timeout: float = 1800) -> subprocess.CompletedProcess:
    return subprocess.run([*PODMAN, *args], capture_output=True, text=True, check=check, timeout=timeout)


def engine(base: str) -> None:
    """Find the runtime and limits under which a container starts on this machine (seen here: crun
    refuses cgroup v1 hybrid mode and raising RLIMIT_NOFILE; runc with lower limits runs)."""
    tried = []
    for runtime in ([], ["--runtime", "runc"]):
        for limits in ([], ["--ulimit", "nofile=1024:1024", "--ulimit", "nproc=1000:1000"]):
            argv = ["podman", *STORE, *runtime, "run", "--rm", *limits, base, "true"]
            done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
            if done.returncode == 0:
                PODMAN[:] = ["podman", *STORE, *runtime]
                LIMITS[:] = limits
                return
            tried.append(
                f"{' '.join(runtime + limits) or 'defaults'}: {(done.stderr.strip().splitlines() or ['?'])[-1]}"
            )
    pytest.skip("no container starts here: " + "; ".join(tried))


def base_image() -> str:
    if os.environ.get("FEDGRASP_CONTAINER_BASE"):
        return os.environ["FEDGRASP_CONTAINER_BASE"]
    if podman("image", "exists", LOCAL_BASE, check=False).returncode == 0:
        return LOCAL_BASE
    pulled = podman("pull", "-q", "docker.io/library/python:3.11-slim-bookworm", check=False, timeout=600)
    if pulled.returncode != 0:
        last = (pulled.stderr.strip().splitlines() or ["?"])[-1]
        pytest.skip(
            f"no base image: pulling python:3.11-slim-bookworm failed ({last}); build one with "
            f"PODMAN='podman --root {ROOT} --storage-driver overlay' deploy/base-image.sh"
        )
    return "docker.io/library/python:3.11-slim-bookworm"


def wheels() -> str | None:
    folder = os.environ.get("FEDGRASP_CONTAINER_WHEELS") or os.environ.get("PIP_FIND_LINKS")
    if folder is None:
        found = subprocess.run(
            [sys.executable, "-m", "pip", "config", "get", "global.find-links"], capture_output=True, text=True
        )
        folder = found.stdout.strip() or None
    return folder if folder and Path(folder).is_dir() else None


@pytest.fixture(scope="module")
def images() -> dict[str, str]:
    if shutil.which("podman") is None:
        pytest.skip("podman is not installed (Debian: apt install podman runc)")
    info = subprocess.run(["podman", *STORE, "info"], capture_output=True, text=True, timeout=300)
    if info.returncode != 0:
        pytest.skip(f"podman's overlay storage is unavailable here: {info.stderr.strip()[-300:]}")
    base, local = base_image(), wheels()
    engine(base)
    ca = Path(os.environ.get("SSL_CERT_FILE") or "/etc/ssl/certs/ca-certificates.crt")
    built = {}
    for target in ("server", "client"):
        tag = f"localhost/fedgrasp-{target}:test"
        argv = ["build", *LIMITS, "--network", "host", "-f", "deploy/Dockerfile", "--target", target, "-t", tag]
        argv += ["--ignorefile", "deploy/Dockerfile.dockerignore"]  # podman 4.3 does not look for it by itself
        argv += ["--build-arg", f"BASE={base}"]
        if local:
            argv += ["--volume", f"{local}:{local}:ro", "--build-arg", f"WHEELS={local}"]
        if ca.is_file():  # this machine's CA bundle (a TLS-inspecting proxy's CA included), for pip
            argv += ["--volume", f"{ca}:/etc/host-ca.crt:ro", "--build-arg", "PIP_CERT=/etc/host-ca.crt"]
        done = subprocess.run([*PODMAN, *argv, str(REPO)], capture_output=True, text=True, timeout=3000)
        assert done.returncode == 0, (
            f"podman build --target {target} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
        )
        built[target] = tag
    return built


def test_one_tiny_round_from_the_images_on_a_private_network(images, tmp_path):
    tag = f"fedgrasp-test-{uuid.uuid4().hex[:8]}"
    tls, runs, data = tmp_path / "tls", tmp_path / "runs", tmp_path / "data"
    subprocess.run(
        [sys.executable, "-m", "deploy.certs", "--out", str(tls), "--san", SERVER_IP, "--site", "lab-a"],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    (tmp_path / "one.toml").write_text(
        'preset = "tiny"\nrounds = 1\nclients = 1\nmin_clients = 1\nround_timeout = 900\n'
        'eval_every = 0\nsites = ["prism-simple"]\n'
    )
    for folder in (runs, data):
        folder.mkdir()
        folder.chmod(0o777)  # the images run as uid 1000
    # the keys stay as deploy.certs wrote them (private keys 0600, the test's user's): the entry point
    # copies them, as root in the container, to a tmpfs only uid 1000 reads (deploy/entrypoint.sh)
    keys = ["--tmpfs", "/run/keys:mode=0700", "-v", f"{tls}:/keys:ro"]
    podman("network", "create", "--internal", "--subnet", SUBNET, tag)
    try:
        podman(
            "run", "-d", *LIMITS, "--name", f"{tag}-server", "--network", tag, "--ip", SERVER_IP,
            *keys, "-v", f"{runs}:/runs", "-v", f"{tmp_path / 'one.toml'}:/one.toml:ro",
            images["server"], "server", "--federation", "/one.toml", "--run-dir", "/runs/one",
            "--host", "0.0.0.0", "--port", "9092", "--isolate", "no", "--tls-ca", "/run/keys/ca.crt",
            "--tls-cert", "/run/keys/server.pem", "--tls-key", "/run/keys/server.key",
            "--site-key", "/run/keys/sites/lab-a.pub",
        )  # fmt: skip
        podman(
            "run", "-d", *LIMITS, "--name", f"{tag}-site", "--network", tag, *keys, "-v", f"{data}:/data",
            images["client"], "client", "--scenario", "prism-simple", "--superlink", f"{SERVER_IP}:9092",
            "--data-dir", "/data", "--isolate", "no", "--tls-ca", "/run/keys/ca.crt",
            "--site-key", "/run/keys/sites/lab-a.key",
        )  # fmt: skip
        waited = podman("wait", f"{tag}-server", timeout=1500)
        logs = podman("logs", f"{tag}-server", check=False)
        assert waited.stdout.strip() == "0", f"server exited {waited.stdout.strip()}:\n{logs.stderr[-4000:]}"
    finally:
        for name in (f"{tag}-site", f"{tag}-server"):
            podman("rm", "-f", "-t", "5", name, check=False)
        podman("network", "rm", "-f", tag, check=False)
    lines = [json.loads(line) for line in (runs / "one" / "metrics.jsonl").read_text().splitlines()]
    done = [line for line in lines if line.get("round") == 1]
    assert done and [c["status"] for c in done[-1]["clients"]] == ["accepted"]
    assert (runs / "one" / "rounds").is_dir() and any((data).rglob("*.mcap"))  # the site rendered its own data
