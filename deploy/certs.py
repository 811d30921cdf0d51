"""`python -m deploy.certs`: the federation's CA, the server's TLS certificate, per-site ECDSA keys.

On the server's machine:   python -m deploy.certs --out certs --san fed.example.org --san 10.0.0.5
On a site's machine:       python -m deploy.certs --out keys --site lab-a   (send keys/sites/lab-a.pub)
Or all at once (tests, compose): both --san and --site in one call.

Files (`Layout`): ca.crt, ca.key, server.pem, server.key, sites/NAME.key, sites/NAME.pub.
Private keys are written 0600 and atomically; an existing CA or site key is never replaced (a site
key is registered with the server, a CA is trusted by every site). The server certificate is
re-issued when the names asked for differ from the ones it has. `localhost` and `127.0.0.1` are
always in its SAN: the server's own tools dial the SuperLink on loopback.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.base.cli import ArgumentParser, run_command
from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes

SITE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
LOOPBACK_NAMES = ("localhost", "127.0.0.1")


@dataclass(frozen=True)
class Layout:
    """Where the files live under one output folder (the compose file and the docs use these names)."""

    root: Path

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca.crt"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca.key"

    @property
    def server_cert(self) -> Path:
        return self.root / "server.pem"

    @property
    def server_key(self) -> Path:
        return self.root / "server.key"

    def site_key(self, name: str) -> Path:
        return self.root / "sites" / f"{name}.key"

    def site_public_key(self, name: str) -> Path:
        return self.root / "sites" / f"{name}.pub"


def write_atomic(path: Path, data: bytes, private: bool) -> None:
    """Write `data` to `path` in one step (shared.base.files); 0600 when `private`, else 0644."""
    atomic_write_bytes(path, data, mode=0o600 if private else 0o644)


def pem_private(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def split_sans(names: list[str]) -> list[x509.GeneralName]:
    """DNS names and IP addresses for a SubjectAlternativeName, loopback first, duplicates dropped."""
    out: list[x509.GeneralName] = []
    for name in dict.fromkeys([*LOOPBACK_NAMES, *names]):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9*]([A-Za-z0-9.-]*[A-Za-z0-9])?", name):
                raise UserError(f"--san {name!r} is neither a host name nor an IP address") from None
            out.append(x509.DNSName(name))
    return out


def san_strings(cert: x509.Certificate) -> set[str]:
    """The DNS names and IP addresses a certificate's SAN names, as text."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {*san.get_values_for_type(x509.DNSName), *(str(a) for a in san.get_values_for_type(x509.IPAddress))}


def make_ca(layout: Layout, days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The existing CA under `layout`, or a new one (ECDSA P-384, self-signed)."""
    if layout.ca_cert.exists() != layout.ca_key.exists():
        raise UserError(f"{layout.root} holds only one of ca.crt and ca.key; restore the other or remove both")
    if layout.ca_cert.exists():
        try:
            cert = x509.load_pem_x509_certificate(layout.ca_cert.read_bytes())
            key = serialization.load_pem_private_key(layout.ca_key.read_bytes(), password=None)
        except ValueError as e:
            raise UserError(f"{layout.ca_cert} or {layout.ca_key} is not a PEM certificate/key ({e})") from None
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise UserError(f"{layout.ca_key} is not an ECDSA key")
        return cert, key
    key = ec.generate_private_key(ec.SECP384R1())
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fedgrasp"),
            x509.NameAttribute(NameOID.COMMON_NAME, "fedgrasp federation CA"),
        ]
    )
    now = dt.datetime.now(dt.UTC)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA384())
    )
    write_atomic(layout.ca_key, pem_private(key), private=True)
    write_atomic(layout.ca_cert, cert.public_bytes(serialization.Encoding.PEM), private=False)
    print(f"certs: new CA {layout.ca_cert} (keep {layout.ca_key} offline after issuing)", file=sys.stderr)
    return cert, key


def make_server_cert(layout: Layout, sans: list[str], days: int) -> None:
    """A server certificate (ECDSA P-256) signed by the CA, naming `sans` plus loopback."""
    wanted = split_sans(sans)  # checked before anything is written
    ca_cert, ca_key = make_ca(layout, days=3650)
    wanted_text = {str(getattr(n, "value", n)) for n in wanted}
    if layout.server_cert.exists() and layout.server_key.exists():
        try:
            current = x509.load_pem_x509_certificate(layout.server_cert.read_bytes())
            current.verify_directly_issued_by(ca_cert)
            if san_strings(current) == wanted_text:
                return
        except (ValueError, TypeError, InvalidSignature):
            pass  # unreadable or from another CA: issue a new one
        print(f"certs: re-issuing {layout.server_cert} for {', '.join(sorted(wanted_text))}", file=sys.stderr)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    first_name = next((s for s in sans if s not in LOOPBACK_NAMES), "localhost")
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(
            x509.Name(
                [
                    x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fedgrasp"),
                    x509.NameAttribute(NameOID.COMMON_NAME, first_name),
                ]
            )
        )
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(wanted), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=True,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    write_atomic(layout.server_key, pem_private(key), private=True)
    write_atomic(layout.server_cert, cert.public_bytes(serialization.Encoding.PEM), private=False)
    print(f"certs: {layout.server_cert} for {', '.join(sorted(wanted_text))}", file=sys.stderr)


def make_site_key(layout: Layout, name: str) -> None:
    """A site's SuperNode key pair (ECDSA P-384, OpenSSH format, as Flower reads it); kept if present."""
    if not SITE_NAME.fullmatch(name):
        raise UserError(f"site name {name!r}: use letters, digits, '.', '_' or '-' (at most 63)")
    private, public = layout.site_key(name), layout.site_public_key(name)
    if private.exists():
        if not public.exists():  # derive the public half again, it is not secret
            try:
                key = serialization.load_ssh_private_key(private.read_bytes(), password=None)
            except (ValueError, TypeError):
                raise UserError(f"{private} exists but is not an unencrypted OpenSSH key; move it away first") from None
            write_atomic(
                public,
                key.public_key().public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH)
                + b"\n",
                private=False,
            )
        return
    key = ec.generate_private_key(ec.SECP384R1())
    write_atomic(
        private,
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.OpenSSH, serialization.NoEncryption()
        ),
        private=True,
    )
    openssh = key.public_key().public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH)
    write_atomic(public, openssh + f" {name}\n".encode(), private=False)
    print(f"certs: site key {private} (stays on the site) and {public} (for the server)", file=sys.stderr)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="python -m deploy.certs", description="Make the federation's CA, server certificate and site keys."
    )
    p.add_argument("--out", type=Path, required=True, help="folder for the files (created; existing keys are kept)")
    p.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="NAME_OR_IP",
        help="a host name or IP address sites dial to reach the server (repeat); makes the CA and server certificate",
    )
    p.add_argument(
        "--site", action="append", default=[], metavar="NAME", help="make the key pair of site NAME (repeat)"
    )
    p.add_argument("--days", type=int, default=825, help="validity of the server certificate in days (default: 825)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        if not args.san and not args.site:
            raise UserError("nothing to make: give --san NAME (server certificate) and/or --site NAME (site keys)")
        if args.days < 1:
            raise UserError(f"--days must be at least 1, got {args.days}")
        layout = Layout(args.out)
        if args.san:
            make_server_cert(layout, args.san, args.days)
        for name in args.site:
            make_site_key(layout, name)
        return 0

    return run_command("certs", body)


if __name__ == "__main__":
    sys.exit(main())
