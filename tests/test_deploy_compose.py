"""deploy/compose.yaml and deploy/Dockerfile stay in step with the commands, the federation file and
the certificate script (the container engine itself cannot run here)."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath

import pytest
import yaml

from client.cli import build_parser as client_parser
from server.cli import build_parser as server_parser
from shared.federation.file import SITE_SCENARIOS, load_federation
from shared.federation.transport import ClientTLS, ServerTLS, split_host_port

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
PARSERS = {"server": server_parser, "client": client_parser}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def parsed(service: dict):
    command = [str(c) for c in service["command"]]
    assert command[0] in PARSERS, command
    parser = PARSERS[command[0]]()
    visible = parser.format_help()
    for flag in (c.split("=")[0] for c in command[1:] if c.startswith("--")):
        assert re.search(rf"(^|\s){re.escape(flag)}\b", visible), f"{command[0]} --help has no {flag}"
    return command[0], parser.parse_args(command[1:])  # values and choices check too


KEYS, KEYS_IN = PurePosixPath("/run/keys"), PurePosixPath("/keys")  # deploy/entrypoint.sh's defaults


def host_path(service: dict, container_path: Path) -> Path:
    """The file on the Docker host that a container path comes from (bind mounts are relative to deploy/;
    the entry point copies /keys to the tmpfs /run/keys, where the commands read them)."""
    if KEYS in PurePosixPath(str(container_path)).parents:
        container_path = Path(str(KEYS_IN / PurePosixPath(str(container_path)).relative_to(KEYS)))
        assert any(t.split(":")[0] == str(KEYS) for t in service.get("tmpfs", [])), "the keys' copies are on disk"
    for volume in service.get("volumes", []):
        source, target = volume.split(":")[:2]
        inside = PurePosixPath(str(container_path))
        if source.startswith(".") and (inside == PurePosixPath(target) or PurePosixPath(target) in inside.parents):
            return (DEPLOY / source / inside.relative_to(target)).resolve()
    raise AssertionError(f"{container_path} is not mounted from the host")


def test_every_command_parses_with_the_real_clis(compose):
    kinds = [parsed(s)[0] for s in compose["services"].values()]
    assert kinds.count("server") == 1 and kinds.count("client") == 4


def test_the_sites_are_the_federation_files_sites_and_reach_the_server(compose):
    services = compose["services"]
    _, server = parsed(services["server"])
    fed = load_federation(REPO / server.federation)  # relative to the image's /app: the repository's layout
    clients = {name: parsed(s)[1] for name, s in services.items() if name != "server"}
    assert all(c.scenario in SITE_SCENARIOS for c in clients.values())
    assert sorted(c.scenario for c in clients.values()) == sorted(fed.sites) and len(clients) == fed.clients
    for args in clients.values():
        assert split_host_port(args.superlink) == ("server", server.port)
        assert not args.insecure
    assert not server.insecure and server.host == "0.0.0.0"
    assert len({str(s.get("volumes")) for s in services.values()}) == len(services)  # no two share their data


def documented_certs_command() -> list[str]:
    """`python -m deploy.certs ...` as compose.yaml and deploy/README.md give it (they must agree)."""
    lines = {
        line.strip().lstrip("#").strip()
        for path in (DEPLOY / "compose.yaml", DEPLOY / "README.md")
        for line in path.read_text().splitlines()
        if "python -m deploy.certs --out deploy/tls" in line
    }
    assert len(lines) == 1, lines
    return shlex.split(lines.pop())


def test_the_tls_files_are_the_ones_the_certificate_script_writes(compose, tmp_path):
    services = compose["services"]
    argv = documented_certs_command()[3:]
    argv[argv.index("--out") + 1] = str(tmp_path / "tls")
    done = subprocess.run([sys.executable, "-m", "deploy.certs", *argv], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    made = lambda host_file: tmp_path / "tls" / host_file.relative_to(DEPLOY / "tls")  # noqa: E731
    _, server = parsed(services["server"])
    tls = ServerTLS.from_args(
        *(made(host_path(services["server"], p)) for p in (server.tls_ca, server.tls_cert, server.tls_key)),
        dial="server",
    )  # the certificate names what the sites dial
    assert tls is not None and [p.name for p in (tls.ca, tls.cert, tls.key)] == ["ca.crt", "server.pem", "server.key"]
    registered = sorted(made(host_path(services["server"], k)) for k in server.site_key)
    clients = [parsed(s)[1] for name, s in services.items() if name != "server"]
    assert registered == sorted(tmp_path / "tls" / "sites" / f"{c.scenario}.pub" for c in clients)
    for service, args in ((s, parsed(s)[1]) for name, s in services.items() if name != "server"):
        key = made(host_path(service, args.site_key))
        assert key == tmp_path / "tls" / "sites" / f"{args.scenario}.key"
        ClientTLS.from_args(made(host_path(service, args.tls_ca)), key)
        private = [v.split(":")[0] for v in service["volumes"] if v.split(":")[0].endswith(".key")]
        assert private == [f"./tls/sites/{args.scenario}.key"], "a site sees another site's key"
    assert not [v for v in services["server"]["volumes"] if v.split(":")[0].endswith(".key") and "server.key" not in v]


def test_named_volumes_are_declared_and_the_network_is_internal(compose):
    used = {
        v.split(":")[0] for s in compose["services"].values() for v in s.get("volumes", []) if not v.startswith(".")
    }
    assert used == set(compose["volumes"])
    assert compose["networks"]["federation"]["internal"] is True
    assert all("ports" not in s for s in compose["services"].values())  # nothing published by default


def test_the_dockerfile_has_both_targets_and_copies_what_exists(compose):
    text = (DEPLOY / "Dockerfile").read_text()
    targets = set(re.findall(r"^FROM \S+ AS (\S+)$", text, flags=re.M))
    assert {s["build"]["target"] for s in compose["services"].values()} <= targets and {"server", "client"} <= targets
    for source in re.findall(r"^COPY (\S+(?: \S+)*) \S+$", text, flags=re.M):
        for part in source.split():
            assert (REPO / part).exists(), part
    for allowed in re.findall(r"^!(\S+)$", (DEPLOY / "Dockerfile.dockerignore").read_text(), flags=re.M):
        assert (REPO / allowed.removesuffix("/**")).exists(), allowed  # what `COPY . ./` lets in
    assert "pip install --no-deps -e ." in text  # `server` submits /app (it holds pyproject.toml) as the Flower app
    assert all((REPO / s["build"]["context"].replace("..", ".")).is_dir() for s in compose["services"].values())


def compose_command() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def test_docker_compose_config_accepts_the_file(tmp_path):
    command = compose_command()
    if command is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed to check the file with")
    # a copy whose tls/ holds the files (compose checks that bind-mounted files exist)
    (tmp_path / "deploy").mkdir()
    shutil.copy(DEPLOY / "compose.yaml", tmp_path / "deploy" / "compose.yaml")
    argv = documented_certs_command()[3:]
    argv[argv.index("--out") + 1] = str(tmp_path / "deploy" / "tls")
    subprocess.run([sys.executable, "-m", "deploy.certs", *argv], cwd=REPO, check=True, capture_output=True)
    done = subprocess.run(
        [*command, "-f", str(tmp_path / "deploy" / "compose.yaml"), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
