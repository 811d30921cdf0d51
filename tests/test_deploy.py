"""Deployment pieces that need no network: the certificate script, the TLS and --insecure rules of
`server` and `client`, and the site-key checks."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from client.supernode import NOT_ACTIVATED, refusal
from server.site_keys import load_site_keys
from shared.base.errors import UserError
from shared.federation.transport import (
    ClientTLS,
    ServerTLS,
    is_loopback,
    require_secure,
    split_host_port,
)

REPO = Path(__file__).resolve().parents[1]


def certs(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.certs", "--out", str(out), *args], cwd=REPO, capture_output=True, text=True
    )


def server_tls_args(tls: Path) -> list[str]:
    """`server`'s TLS options for the files `deploy.certs` wrote into `tls`."""
    return [
        "--tls-ca",
        str(tls / "ca.crt"),
        "--tls-cert",
        str(tls / "server.pem"),
        "--tls-key",
        str(tls / "server.key"),
    ]


@pytest.fixture(scope="module")
def tls(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tls")
    done = certs(out, "--san", "fed.example.org", "--san", "10.0.0.5", "--site", "lab-a", "--site", "lab-b")
    assert done.returncode == 0, done.stderr
    return out


def test_certs_writes_a_ca_a_server_certificate_and_site_keys(tls):
    ca = x509.load_pem_x509_certificate((tls / "ca.crt").read_bytes())
    server = x509.load_pem_x509_certificate((tls / "server.pem").read_bytes())
    server.verify_directly_issued_by(ca)
    san = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "fed.example.org"}
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.5"}
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ("lab-a", "lab-b"):  # the formats Flower reads: OpenSSH ECDSA, private and public
        private = serialization.load_ssh_private_key((tls / "sites" / f"{name}.key").read_bytes(), password=None)
        public = serialization.load_ssh_public_key((tls / "sites" / f"{name}.pub").read_bytes())
        assert isinstance(private, ec.EllipticCurvePrivateKey) and private.curve.name == "secp384r1"
        assert private.public_key().public_numbers() == public.public_numbers()
    for secret in ("ca.key", "server.key", "sites/lab-a.key", "sites/lab-b.key"):
        assert stat.S_IMODE((tls / secret).stat().st_mode) == 0o600, secret
    assert not list(tls.rglob(".*.tmp"))


def test_certs_keeps_the_ca_and_site_keys_and_reissues_the_server_certificate_for_new_names(tmp_path):
    kept = [tmp_path / "ca.key", tmp_path / "ca.crt", tmp_path / "sites" / "s1.key"]
    assert certs(tmp_path, "--san", "a.example", "--site", "s1").returncode == 0
    first = [p.read_bytes() for p in kept] + [(tmp_path / "server.pem").read_bytes()]
    assert certs(tmp_path, "--san", "a.example", "--site", "s1").returncode == 0  # nothing to do
    assert [p.read_bytes() for p in kept] + [(tmp_path / "server.pem").read_bytes()] == first
    assert certs(tmp_path, "--san", "b.example", "--site", "s1").returncode == 0  # new names: new server certificate
    assert [p.read_bytes() for p in kept] == first[:3]
    server = x509.load_pem_x509_certificate((tmp_path / "server.pem").read_bytes())
    names = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
        x509.DNSName
    )
    assert "b.example" in names and "a.example" not in names


@pytest.mark.parametrize(
    "args, message",
    [
        ((), "nothing to make"),
        (("--san", "bad name!"), "neither a host name nor an IP address"),
        (("--site", "../evil"), "site name"),
        (("--san", "x.example", "--days", "0"), "--days"),
    ],
)
def test_certs_bad_input_is_one_line_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "tls"
    done = certs(out, *args)
    assert done.returncode == 2 and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert not out.exists()


def test_loopback_and_addresses():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "10.0.0.5", "fed.example.org"))
    assert split_host_port("[::1]:9092") == ("::1", 9092) and split_host_port("server:9092") == ("server", 9092)
    for bad in ("server", "server:", ":9092", "server:x", "server:70000"):
        with pytest.raises(UserError, match="HOST:PORT"):
            split_host_port(bad)


def test_plain_connections_beyond_loopback_need_insecure_which_warns(capsys):
    require_secure("server", "127.0.0.1", None, False, "the SuperLink")  # loopback without TLS: as before
    for host in ("0.0.0.0", "10.0.0.5", "fed.example.org"):
        with pytest.raises(UserError, match="not loopback"):
            require_secure("client", host, None, False, f"the SuperLink at {host}")
    require_secure("client", "10.0.0.5", None, True, "the SuperLink at 10.0.0.5:9092")
    assert "warning: --insecure" in capsys.readouterr().err
    with pytest.raises(UserError, match="exclude each other"):
        require_secure("client", "10.0.0.5", object(), True, "x")


def test_server_tls_files_are_checked_together(tls, tmp_path):
    ok = ServerTLS.from_args(tls / "ca.crt", tls / "server.pem", tls / "server.key", "10.0.0.5")
    assert ok is not None and "--enable-supernode-auth" in ok.superlink_args()
    assert ServerTLS.from_args(None, None, None, "127.0.0.1") is None
    with pytest.raises(UserError, match="all three"):
        ServerTLS.from_args(tls / "ca.crt", tls / "server.pem", None, "127.0.0.1")
    with pytest.raises(UserError, match="does not name 10.9.9.9"):
        ServerTLS.from_args(tls / "ca.crt", tls / "server.pem", tls / "server.key", "10.9.9.9")
    with pytest.raises(UserError, match="does not belong"):
        ServerTLS.from_args(tls / "ca.crt", tls / "server.pem", tls / "ca.key", "127.0.0.1")
    assert certs(tmp_path, "--san", "10.0.0.5").returncode == 0
    with pytest.raises(UserError, match="not signed by"):
        ServerTLS.from_args(tmp_path / "ca.crt", tls / "server.pem", tls / "server.key", "127.0.0.1")
    with pytest.raises(UserError, match="no such file"):
        ServerTLS.from_args(tls / "missing.crt", tls / "server.pem", tls / "server.key", "127.0.0.1")


def test_client_tls_needs_the_ca_and_a_private_site_key(tls):
    assert ClientTLS.from_args(tls / "ca.crt", tls / "sites" / "lab-a.key").supernode_args()[0] == "--root-certificates"
    with pytest.raises(UserError, match="both --tls-ca"):
        ClientTLS.from_args(tls / "ca.crt", None)
    with pytest.raises(UserError, match="not an unencrypted OpenSSH private key"):
        ClientTLS.from_args(tls / "ca.crt", tls / "sites" / "lab-a.pub")
    with pytest.raises(UserError, match="not a PEM certificate"):
        ClientTLS.from_args(tls / "sites" / "lab-a.pub", tls / "sites" / "lab-a.key")


def test_site_keys_must_be_distinct_public_keys(tls):
    keys = load_site_keys([tls / "sites" / "lab-a.pub", tls / "sites" / "lab-b.pub"])
    assert [k.name for k in keys] == ["lab-a", "lab-b"] and keys[0].fingerprint != keys[1].fingerprint
    with pytest.raises(UserError, match="repeats"):
        load_site_keys([tls / "sites" / "lab-a.pub", tls / "sites" / "lab-a.pub"])
    with pytest.raises(UserError, match="not an OpenSSH public key"):
        load_site_keys([tls / "sites" / "lab-a.key"])


def run_cli(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(Path(sys.executable).with_name(name)), *args], capture_output=True, text=True, timeout=120
    )


def test_server_refuses_before_writing_anything(tls, tmp_path):
    fed = tmp_path / "two.toml"
    fed.write_text('preset = "tiny"\nrounds = 1\nclients = 2\nmin_clients = 2\nround_timeout = 60\neval_every = 0\n')
    run_dir = tmp_path / "run"
    cases = [
        (("--host", "0.0.0.0"), "is not loopback"),
        (
            (
                "--host",
                "10.0.0.5",
                *server_tls_args(tls),
                "--site-key",
                str(tls / "sites" / "lab-a.pub"),
            ),
            "only 1 have a registered key",
        ),
        (("--site-key", str(tls / "sites" / "lab-a.pub")), "--site-key needs TLS"),
    ]
    for extra, message in cases:
        done = run_cli("server", "--federation", str(fed), "--run-dir", str(run_dir), *extra)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
    assert not run_dir.exists()


def test_client_refuses_a_plain_connection_to_another_machine():
    done = run_cli("client", "--scenario", "prism-simple", "--superlink", "10.0.0.5:9092")
    assert done.returncode == 2 and "is not loopback" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_why_a_supernode_gave_up_is_told_in_words():
    # lines flower-supernode 1.42 printed here when it was refused
    assert refusal("[code: 2004] Failed to activate SuperNode.") == NOT_ACTIVATED
    assert "not signed by --tls-ca" in refusal(
        "[SSL: CERTIFICATE_VERIFY_FAILED] certificate verify failed: "
        "unable to get local issuer certificate (_ssl.c:1006)"
    )
    assert "does not name the address" in refusal(
        "[SSL: CERTIFICATE_VERIFY_FAILED] certificate verify failed: IP address "
        "mismatch, certificate is not valid for '10.0.0.9'. (_ssl.c:1006)"
    )
    assert refusal("INFO :      Starting Flower SuperNode") is None


def fake_supernode(
    tmp_path: Path, refusals: int, line: str = "[code: 2004] Failed to activate SuperNode."
) -> list[str]:
    """A stand-in for flower-supernode: refused `refusals` times (it counts its starts in a file), then runs and exits 0."""
    count = tmp_path / "starts"
    script = (
        f"import pathlib, sys; p = pathlib.Path({str(count)!r}); n = int(p.read_text()) if p.exists() else 0; "
        f"p.write_text(str(n + 1)); print({line!r}) if n < {refusals} else None; sys.exit(1 if n < {refusals} else 0)"
    )
    return [sys.executable, "-c", script]


def starts(tmp_path: Path) -> int:
    return int((tmp_path / "starts").read_text())


def test_a_refused_activation_is_retried_until_it_is_accepted(tmp_path, monkeypatch, capsys):
    import client.supernode as supernode

    monkeypatch.setattr(supernode, "REJOIN_PAUSE", 0.05)
    assert supernode.join(fake_supernode(tmp_path, refusals=2), {}, "10.0.0.5:9092", rejoin_wait=30) == 0
    assert starts(tmp_path) == 3 and capsys.readouterr().err.count("trying again") == 2


def test_a_refused_activation_gives_up_after_the_rejoin_wait(tmp_path, monkeypatch):
    import client.supernode as supernode

    monkeypatch.setattr(supernode, "REJOIN_PAUSE", 0.05)
    with pytest.raises(UserError, match="its key is not registered"):
        supernode.join(fake_supernode(tmp_path, refusals=10**6), {}, "10.0.0.5:9092", rejoin_wait=0.5)
    assert starts(tmp_path) > 1


def test_an_untrusted_certificate_is_not_retried(tmp_path):
    import client.supernode as supernode

    with pytest.raises(UserError, match="not signed by --tls-ca"):
        supernode.join(
            fake_supernode(tmp_path, 1, "[SSL: CERTIFICATE_VERIFY_FAILED] certificate verify failed"),
            {},
            "10.0.0.5:9092",
            rejoin_wait=60,
        )
    assert starts(tmp_path) == 1


def test_a_private_key_readable_by_others_warns(tls, tmp_path, capsys):
    import shutil

    from shared.federation.transport import load_site_private_key

    key = tmp_path / "lab-a.key"
    shutil.copy(tls / "sites" / "lab-a.key", key)
    key.chmod(0o600)
    load_site_private_key(key)
    assert "readable by other users" not in capsys.readouterr().err
    key.chmod(0o644)
    load_site_private_key(key)
    assert f"--site-key {key} is readable by other users (mode 644): chmod 600 it" in capsys.readouterr().err


def test_an_expired_or_future_certificate_is_named_as_such(tls):
    import datetime

    from shared.federation.transport import load_certificate

    cert = load_certificate(tls / "server.pem", "--tls-cert")
    later = cert.not_valid_after_utc + datetime.timedelta(days=1)
    with pytest.raises(UserError, match=r"--tls-cert: .*server.pem expired on \d{4}-\d\d-\d\d"):
        load_certificate(tls / "server.pem", "--tls-cert", now=later)
    earlier = cert.not_valid_before_utc - datetime.timedelta(days=1)
    with pytest.raises(UserError, match="is not valid before"):
        load_certificate(tls / "server.pem", "--tls-cert", now=earlier)


@pytest.mark.parametrize("prog", ["server", "client"])
def test_ports_out_of_range_are_one_line(prog):
    argv = [str(Path(sys.executable).with_name(prog)), "--port", "70000"]
    if prog == "client":
        argv += ["--scenario", "prism-simple"]
    done = subprocess.run(argv, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"{prog}: error: argument --port: a TCP port is 1 to 65535, got 70000 (see --help)"
    ]
