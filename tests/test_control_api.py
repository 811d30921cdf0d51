"""The sites' port serves the Fleet API only: a real SuperLink on a loopback port,
the real nginx proxy in front of it, and Control API requests that must be refused through the
proxy from loopback, however their path is spelled, while the same requests sent to the SuperLink
itself are answered (so they are real Control API requests). The netns test refuses them from
another host (tests/test_deploy_netns.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from server.proxy import (
    DENIED,
    SIGNED,
    check_proxy,
    fleet_routes,
    nginx_conf,
    post,
    start_proxy,
    throwaway_signature,
)
from server.superlink import flwr_env, start_superlink
from shared.base.errors import UserError
from shared.base.processes import listening_inodes, owns_listener, stop_group
from shared.federation.transport import ServerTLS, spare_loopback_port

REPO = Path(__file__).resolve().parents[1]
CONTROL = ["/v1/control/list-runs", "/v1/control/start-run"]
SPELLINGS = [
    "/v1/fleet/../control/list-runs",
    "/v1/fleet/%2e%2e/control/list-runs",
    "/v1/fleet/pull-messages/../../control/list-runs",
    "/v1/fleet/..%2fcontrol/list-runs",
    "//v1/control/list-runs",
    "/v1/control/list-runs?x=/v1/fleet/pull-messages",
    "/v1/runtime/get-run",
    "/docs",
]


def cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:
        return b""


def nginx_or_skip():
    from server.proxy import find_nginx

    try:
        return find_nginx()
    except UserError as e:
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def link_and_proxy(tmp_path_factory):
    """A SuperLink with TLS on a loopback port and the proxy on another: (proxy port, SuperLink port, tls, env)."""
    nginx_or_skip()
    tmp = tmp_path_factory.mktemp("proxy")
    subprocess.run(
        [sys.executable, "-m", "deploy.certs", "--out", str(tmp / "tls"), "--san", "localhost", "--site", "a"],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    tls = ServerTLS.from_args(tmp / "tls/ca.crt", tmp / "tls/server.pem", tmp / "tls/server.key", "127.0.0.1")
    assert tls is not None
    link_port, proxy_port = spare_loopback_port(), spare_loopback_port()
    env = flwr_env(tmp, "127.0.0.1", link_port, tls)
    link = start_superlink(tmp, "127.0.0.1", link_port, tls, env)
    try:
        proxy = start_proxy(tmp, "127.0.0.1", proxy_port, link_port, tls)
        try:
            yield proxy_port, link_port, tls, env, proxy
        finally:
            stop_group(proxy)
    finally:
        stop_group(link)


@pytest.mark.slow
def test_control_api_refused_through_the_proxy_on_loopback(link_and_proxy):
    proxy_port, link_port, tls, _, _ = link_and_proxy
    for path in CONTROL + SPELLINGS:
        status, headers = post(f"https://127.0.0.1:{proxy_port}{path}", tls)
        assert status == 403 and DENIED.lower() in headers, (path, status)
    # the same request straight to the SuperLink is a real Control API call, and it is answered
    assert post(f"https://127.0.0.1:{link_port}/v1/control/list-runs", tls)[0] == 200


@pytest.mark.slow
def test_control_api_refused_to_flowers_own_cli_through_the_proxy(link_and_proxy, tmp_path):
    proxy_port, link_port, tls, env, _ = link_and_proxy
    flwr = str(Path(sys.executable).with_name("flwr"))
    direct = subprocess.run([flwr, "ls", "local", "--format", "json"], env=env, capture_output=True, text=True)
    assert json.loads(direct.stdout)["success"] is True, direct.stdout + direct.stderr
    home = tmp_path / "home"
    home.mkdir()
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "p"\n\n[superlink.p]\naddress = "127.0.0.1:{proxy_port}"\n'
        f'root-certificates = "{tls.ca}"\n'
    )
    refused = subprocess.run(
        [flwr, "ls", "p", "--format", "json"], env={**env, "FLWR_HOME": str(home)}, capture_output=True, text=True
    )
    answer = json.loads(refused.stdout)  # `flwr ls --format json` reports the failure in its JSON
    assert answer["success"] is False and "403" in answer["error-message"] and "runs" not in answer, answer


@pytest.mark.slow
def test_control_api_proxy_passes_the_fleet_routes_and_only_posts(link_and_proxy):
    proxy_port, _, tls, _, proxy = link_and_proxy
    check_proxy("127.0.0.1", proxy_port, tls)  # what `server` runs before the federation opens
    signed = throwaway_signature()  # Flower's own signature by a key of no site's: checked upstream, refused there
    forged = dict.fromkeys(SIGNED, "0")  # the header names with values that cannot be a signature
    for route in fleet_routes():
        status, headers = post(f"https://127.0.0.1:{proxy_port}{route}", tls, headers=signed)
        assert DENIED.lower() not in headers and status == 401, (route, status)  # the SuperLink's signature check
        status, headers = post(f"https://127.0.0.1:{proxy_port}{route}", tls)  # unsigned: refused by nginx
        assert status == 403 and headers[DENIED.lower()] == "unsigned", (route, status)
        one_missing = {k: v for k, v in signed.items() if k != "flwr-signature"}
        assert post(f"https://127.0.0.1:{proxy_port}{route}", tls, headers=one_missing)[0] == 403
        assert post(f"https://127.0.0.1:{proxy_port}{route}", tls, headers=forged)[0] == 403
    import httpx

    with httpx.Client(verify=str(tls.ca)) as client:
        assert client.get(f"https://127.0.0.1:{proxy_port}{fleet_routes()[0]}").status_code == 403
    # the sites' port is the door's, which passes connections to nginx (server/proxy.py: start_door)
    door = next(p for p in Path("/proc").glob("[0-9]*") if f"--exit-with\0{proxy.pid}\0".encode() in cmdline(p))
    assert owns_listener(int(door.name), proxy_port) is True


@pytest.mark.slow
def test_control_api_superlink_listens_on_loopback_only(link_and_proxy):
    _, link_port, _, _, _ = link_and_proxy
    addresses = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not Path(table).exists():
            continue
        for row in Path(table).read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            if state == "0A" and int(local.split(":")[1], 16) == link_port:
                addresses.add(local.split(":")[0])
    assert addresses == {"0100007F"}, addresses  # 127.0.0.1, and nothing else
    assert listening_inodes(link_port)


def test_control_api_nginx_conf_names_every_fleet_route_and_no_other():
    conf = nginx_conf(Path("/srv/run/proxy"), "0.0.0.0", 9092, 40000, None)  # writes nothing
    routes = fleet_routes()
    assert routes and all(r.startswith("/v1/fleet/") for r in routes)
    assert all(r.rsplit("/", 1)[1] in conf for r in routes)
    assert "control" not in conf and "runtime" not in conf
    assert "listen 0.0.0.0:9092;" in conf and "proxy_pass http://127.0.0.1:40000/v1/fleet/$route;" in conf


def test_control_api_nginx_conf_quotes_paths_and_refuses_what_cannot_be_quoted():
    conf = nginx_conf(Path("/srv/my run;x/proxy"), "0.0.0.0", 9092, 40000, None)
    assert (
        'pid "/srv/my run;x/proxy/nginx.pid";' in conf and 'access_log "/srv/my run;x/proxy/access.log" wire;' in conf
    )
    assert "log_format wire '$remote_addr - " in conf and "$request_length $bytes_sent $msec';" in conf
    with pytest.raises(UserError, match="cannot be given to nginx"):
        nginx_conf(Path('/srv/a"b'), "0.0.0.0", 9092, 40000, None)


def test_control_api_a_certificate_naming_only_addresses_is_refused(tmp_path):
    """nginx verifies the upstream by a DNS name only: a user's certificate with addresses alone is an
    error, not a silently unverified hop (deploy.certs always adds localhost)."""
    import datetime
    import ipaddress
    from types import SimpleNamespace

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "10.0.0.5")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(1)
        .not_valid_before(now)
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("10.0.0.5"))]), False)
        .sign(key, hashes.SHA256())
    )
    pem = tmp_path / "server.pem"
    pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    tls = SimpleNamespace(cert=pem, key=tmp_path / "server.key", ca=pem)
    with pytest.raises(UserError, match="names only IP addresses"):
        nginx_conf(tmp_path, "127.0.0.1", 9092, 40000, tls)


def test_control_api_missing_nginx_is_one_line(monkeypatch, tmp_path):
    from server.proxy import find_nginx

    monkeypatch.setenv("FEDGRASP_NGINX", str(tmp_path / "nope"))
    with pytest.raises(UserError, match="FEDGRASP_NGINX=.* is not an executable file"):
        find_nginx()


def test_control_api_body_cap_fits_a_chunk_or_under_secagg_the_masked_update():
    from server.federated_run import reply_limits
    from server.grid import bytes_for_sizes, objects_for
    from server.proxy import MAX_BODY, secure_body_limit
    from shared.federation.packing import Layout
    from shared.federation.settings import RunSettings

    assert MAX_BODY == "11m" and secure_body_limit(1000) == MAX_BODY  # one 5 MiB chunk, twice, and slack
    assert secure_body_limit(87_300_000) == f"{-(-(8 * 87_300_000 + 2 * 2**20) // 2**20)}m"  # paper: ~668 MiB
    assert reply_limits(RunSettings(secure_aggregation=False)).body == MAX_BODY
    from shared.config.presets import get_preset
    from shared.nerf.build import build_model

    model, _ = build_model(get_preset("tiny"), None, 0)
    floats = sum(p.numel() for p in model.state_dict().values() if p.is_floating_point())
    assert reply_limits(RunSettings(preset="tiny", secure_aggregation=True)).body == secure_body_limit(floats)
    # the SuperLink's reply cap, counted on the meta device, is the ServerApp's on the real packed model
    packed = Layout.of(model.state_dict()).pack(model.state_dict())
    plain = reply_limits(RunSettings(preset="tiny", secure_aggregation=False))
    assert plain.objects == objects_for(packed)
    assert plain.nbytes == bytes_for_sizes([a.nbytes for a in packed.values()])
    assert "client_max_body_size 700m;" in nginx_conf(Path("/srv/p"), "0.0.0.0", 9092, 40000, None, "700m")
