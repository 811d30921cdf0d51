"""How `server` and `client` talk: TLS files, SuperNode keys, and the rule for plain connections.

Secure by default: a SuperLink that listens on, or a SuperNode that dials, anything but loopback
needs TLS, or an explicit `--insecure` (which warns). Loopback without TLS stays allowed (one
machine, tests). Files are checked here so that a mistake is one line, not a Flower traceback.
"""

from __future__ import annotations

import datetime
import ipaddress
import socket
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from shared.base.errors import UserError

ALL_INTERFACES = ("0.0.0.0", "::", "")
# Flower's SuperExec (started by the SuperLink for the ServerApp, by each SuperNode for its
# ClientApp) looks for a new task every second by default; a tenth of that takes a few local
# requests a second and starts each round's apps up to 0.9 s sooner.
FLOWER_POLLING = {"FLWR_SUPEREXEC_TASK_POLL_INTERVAL": "0.1"}


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and `localhost`; a bind-all address is not loopback."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def split_host_port(address: str) -> tuple[str, int]:
    """`HOST:PORT` or `[V6]:PORT` -> (host, port); a one-line error otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"--superlink must be HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


def dial_host(bind_host: str) -> str:
    """The address this machine's own tools dial to reach a SuperLink bound to `bind_host`."""
    return "127.0.0.1" if bind_host in ALL_INTERFACES else bind_host.strip("[]")


def warn_insecure(prog: str, what: str) -> None:
    print(
        f"{prog}: warning: --insecure: {what} is not encrypted and not authenticated; anyone on the path can "
        "read the weights, and anyone who reaches the SuperLink can join or submit runs",
        file=sys.stderr,
    )


def require_file(path: Path, option: str) -> Path:
    if not Path(path).is_file():
        raise UserError(f"{option}: no such file {path}")
    return Path(path)


def load_certificate(path: Path, option: str, now: datetime.datetime | None = None) -> x509.Certificate:
    """A PEM certificate that is valid now (an expired or not yet valid one is a one-line error)."""
    try:
        cert = x509.load_pem_x509_certificate(require_file(path, option).read_bytes())
    except ValueError:
        raise UserError(f"{option}: {path} is not a PEM certificate") from None
    now = now or datetime.datetime.now(datetime.UTC)
    if cert.not_valid_after_utc < now:
        raise UserError(
            f"{option}: {path} expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC "
            "(re-issue it: python -m deploy.certs keeps the CA and site keys)"
        )
    if cert.not_valid_before_utc > now:
        raise UserError(f"{option}: {path} is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    return cert


def private_file(path: Path, option: str) -> Path:
    """`path`, with a warning when others than its owner may read it (a private key must not be)."""
    mode = require_file(path, option).stat().st_mode & 0o777
    if mode & 0o077:
        print(
            f"fedgrasp: WARNING: {option} {path} is readable by other users (mode {mode:o}): chmod 600 it",
            file=sys.stderr,
        )
    return Path(path)


def load_site_private_key(path: Path, option: str = "--site-key") -> ec.EllipticCurvePrivateKey:
    """A SuperNode key as Flower reads it: OpenSSH-format ECDSA, unencrypted."""
    try:
        key = serialization.load_ssh_private_key(private_file(path, option).read_bytes(), password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm):
        raise UserError(
            f"{option}: {path} is not an unencrypted OpenSSH private key "
            "(make one with python -m deploy.certs --site NAME)"
        ) from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise UserError(f"{option}: {path} is not an ECDSA key (Flower needs ECDSA)")
    return key


def load_site_public_key(path: Path, option: str = "--site-key") -> ec.EllipticCurvePublicKey:
    try:
        key = serialization.load_ssh_public_key(require_file(path, option).read_bytes())
    except (ValueError, UnsupportedAlgorithm):
        raise UserError(f"{option}: {path} is not an OpenSSH public key (the site's NAME.pub)") from None
    if not isinstance(key, ec.EllipticCurvePublicKey):
        raise UserError(f"{option}: {path} is not an ECDSA public key (Flower needs ECDSA)")
    return key


def cert_names(cert: x509.Certificate) -> set[str]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {
        *(n.lower() for n in san.get_values_for_type(x509.DNSName)),
        *(str(a) for a in san.get_values_for_type(x509.IPAddress)),
    }


def names_host(cert: x509.Certificate, host: str) -> bool:
    try:
        host = str(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        host = host.lower()
    return host in cert_names(cert)


@dataclass(frozen=True)
class ServerTLS:
    """The SuperLink's CA certificate, certificate and key (all three, checked to belong together)."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def from_args(cls, ca: Path | None, cert: Path | None, key: Path | None, dial: str) -> ServerTLS | None:
        given = [p for p in (ca, cert, key) if p is not None]
        if not given:
            return None
        if len(given) != 3:
            raise UserError(
                "TLS needs all three of --tls-ca, --tls-cert and --tls-key (python -m deploy.certs makes them)"
            )
        assert ca is not None and cert is not None and key is not None  # all three given (checked above)
        ca_cert, server_cert = load_certificate(ca, "--tls-ca"), load_certificate(cert, "--tls-cert")
        try:
            key_obj = serialization.load_pem_private_key(private_file(key, "--tls-key").read_bytes(), password=None)
        except (ValueError, TypeError, UnsupportedAlgorithm):
            raise UserError(f"--tls-key: {key} is not an unencrypted PEM private key") from None
        if key_obj.public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        ) != server_cert.public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        ):
            raise UserError(f"--tls-key {key} does not belong to --tls-cert {cert}")
        try:
            server_cert.verify_directly_issued_by(ca_cert)
        except (ValueError, TypeError, InvalidSignature):
            raise UserError(f"--tls-cert {cert} is not signed by --tls-ca {ca}") from None
        if not names_host(server_cert, dial):
            raise UserError(
                f"--tls-cert {cert} does not name {dial} (its names: {', '.join(sorted(cert_names(server_cert)))}); "
                f"the server's own tools dial {dial}: re-issue it with python -m deploy.certs --san {dial}"
            )
        return cls(Path(ca).resolve(), Path(cert).resolve(), Path(key).resolve())

    def superlink_args(self) -> list[str]:
        """flower-superlink options: TLS on, and then SuperNode authentication always on."""
        return [
            "--ssl-ca-certfile",
            str(self.ca),
            "--ssl-certfile",
            str(self.cert),
            "--ssl-keyfile",
            str(self.key),
            "--enable-supernode-auth",
        ]


@dataclass(frozen=True)
class ClientTLS:
    """What a site needs to dial a TLS SuperLink: the federation's CA certificate and its own key."""

    ca: Path
    key: Path

    @classmethod
    def from_args(cls, ca: Path | None, key: Path | None) -> ClientTLS | None:
        if ca is None and key is None:
            return None
        if ca is None or key is None:
            raise UserError(
                "TLS needs both --tls-ca (the federation's ca.crt) and --site-key (this site's key): "
                "a TLS server authenticates every site"
            )
        load_certificate(ca, "--tls-ca")
        load_site_private_key(key)
        return cls(Path(ca).resolve(), Path(key).resolve())

    def supernode_args(self) -> list[str]:
        return ["--root-certificates", str(self.ca), "--auth-supernode-private-key", str(self.key)]


def require_secure(prog: str, host: str, tls: object | None, insecure: bool, what: str) -> None:
    """Refuse plain connections beyond loopback unless --insecure was given (which then warns)."""
    if tls is not None and insecure:
        raise UserError("--insecure and TLS options exclude each other")
    if insecure:
        warn_insecure(prog, what)
    elif tls is None and not is_loopback(host):
        raise UserError(
            f"{what} is not loopback: give the TLS options (see deploy/README.md), "
            "or --insecure to run unencrypted on a network you trust"
        )


def accepts_connections(host: str, port: int, timeout: float = 0.5) -> bool:
    """Whether a TCP connection to host:port opens now (the server's and the site's wait for a listener)."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def spare_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
