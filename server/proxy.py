"""The sites' port: nginx in front of a loopback SuperLink, passing the Fleet API and nothing else.

Flower 1.42's SuperLink serves its Fleet, Control and runtime APIs on one HTTP port, and the Control
API (submit an app: code on the server and every site; register node keys) has no authentication.
So the SuperLink listens on a loopback port only, which the server's own tools (`flwr run`,
`flwr ls`) dial, and nginx serves the address the sites dial: it terminates TLS with the server's
certificate and forwards POSTs to the Fleet API's routes, each rewritten to its fixed path (what
the SuperLink receives is one of those paths, whatever the client's URI spelled); every other
request gets 403 from nginx itself, loopback included. The route list comes from Flower's own Fleet
router, so a Flower upgrade that adds a route is followed. Upstream, nginx speaks TLS again to the
SuperLink (SuperNode authentication needs it) and checks its certificate against the CA.

`check_proxy` proves it before any site is let in: a Control API request through the proxy is
refused and a Fleet API request reaches the SuperLink.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import shutil
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path

from shared.errors import UserError
from shared.files import atomic_write_text
from shared.processes import owns_listener, stop_group, tied_to_parent
from shared.transport import ServerTLS, cert_names, dial_host, load_certificate

UPSTREAM_HOST = "127.0.0.1"
MAX_BODY = "4g"  # a push-object carries one chunk of model weights; paper-scale models stay well below
TIMEOUT_S = 900  # pull-messages may wait for a round; nginx's 60 s default would cut it
DENIED = "X-Fedgrasp-Proxy"  # the header nginx adds to its own refusals (never on the SuperLink's replies)


def find_nginx() -> Path:
    """nginx: $FEDGRASP_NGINX, else the one `make` unpacked beside this Python, else on PATH."""
    named = os.environ.get("FEDGRASP_NGINX")
    if named:
        if Path(named).is_file() and os.access(named, os.X_OK):
            return Path(named)
        raise UserError(f"FEDGRASP_NGINX={named} is not an executable file")
    found = shutil.which("nginx")
    for path in [Path(sys.executable).with_name("nginx"), *([Path(found)] if found else []), Path("/usr/sbin/nginx")]:
        if path.is_file() and os.access(path, os.X_OK):
            return path
    raise UserError(
        "nginx not found: the server's public port is an nginx proxy (apt install nginx, or `make install`, "
        "which unpacks Debian's package into .venv/bin; or set FEDGRASP_NGINX)"
    )


def fleet_routes() -> list[str]:
    """The Fleet API's paths, from Flower's own router (e.g. /v1/fleet/pull-messages)."""
    from flwr.superlink.routers.fleet.router import router

    return sorted(str(getattr(r, "path", "")) for r in router.routes if str(getattr(r, "path", "")).startswith("/"))


def upstream_name(tls: ServerTLS) -> str | None:
    """The name nginx checks the SuperLink's certificate for: one of its DNS names (nginx matches
    host names only, not IP addresses), `localhost` first; None when it names only addresses."""
    names = sorted(cert_names(load_certificate(tls.cert, "--tls-cert")), key=lambda n: n != "localhost")
    return next((n for n in names if not is_address(n)), None)


def is_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def nginx_conf(folder: Path, host: str, port: int, upstream_port: int, tls: ServerTLS | None) -> str:
    """nginx.conf for the proxy: state under `folder`, listening on host:port. Upstream, the
    SuperLink's certificate is verified against the CA and one of its DNS names; a certificate with
    addresses alone is verified by nobody there (the SuperLink's loopback port was checked to be its own)."""
    names = "|".join(r.rsplit("/", 1)[1] for r in fleet_routes())
    prefix = fleet_routes()[0].rsplit("/", 1)[0]
    listen = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    scheme = "https" if tls else "http"
    server_tls = upstream_tls = ""
    if tls:
        server_tls = (
            f"listen {listen} ssl;\n    ssl_certificate {tls.cert};\n    ssl_certificate_key {tls.key};\n"
            "    ssl_protocols TLSv1.2 TLSv1.3;"
        )
        name = upstream_name(tls)
        upstream_tls = "proxy_ssl_protocols TLSv1.2 TLSv1.3;"
        if name is not None:
            upstream_tls += (
                f"\n      proxy_ssl_verify on;\n      proxy_ssl_trusted_certificate {tls.ca};"
                f"\n      proxy_ssl_name {name};\n      proxy_ssl_server_name on;"
            )
    else:
        server_tls = f"listen {listen};"
    temp = "\n  ".join(
        f"{kind}_temp_path {folder / kind};" for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    return f"""# written by fedgrasp's server (server/proxy.py) for this run; rewritten at every start
worker_processes 1;
pid {folder / "nginx.pid"};
error_log {folder / "error.log"} warn;
events {{ worker_connections 512; }}
http {{
  access_log {folder / "access.log"};
  {temp}
  client_max_body_size {MAX_BODY};
  proxy_read_timeout {TIMEOUT_S}s;
  proxy_send_timeout {TIMEOUT_S}s;
  proxy_request_buffering off;
  proxy_buffering off;
  server_tokens off;
  server {{
    {server_tls}
    location ~ ^{prefix}/({names})$ {{
      limit_except POST {{ deny all; }}
      proxy_pass {scheme}://{UPSTREAM_HOST}:{upstream_port}{prefix}/$1;
      proxy_http_version 1.1;
      proxy_set_header Host $host;
      {upstream_tls}
    }}
    location / {{
      add_header {DENIED} denied always;
      return 403;
    }}
  }}
}}
"""


def start_proxy(run_dir: Path, host: str, port: int, upstream_port: int, tls: ServerTLS | None) -> subprocess.Popen:
    """nginx in the foreground, tied to this process, listening (checked: by itself) on host:port."""
    folder = (run_dir / "proxy").resolve()
    folder.mkdir(parents=True, exist_ok=True)
    conf = folder / "nginx.conf"
    atomic_write_text(conf, nginx_conf(folder, host, port, upstream_port, tls))
    proc = subprocess.Popen(
        [str(find_nginx()), "-p", str(folder), "-e", str(folder / "error.log"), "-c", str(conf), "-g", "daemon off;"],
        stdout=open(run_dir / "proxy.log", "ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        **tied_to_parent(),
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log = (folder / "error.log").read_text(errors="replace").strip().splitlines()
            raise UserError(f"nginx exited with code {proc.returncode}: {log[-1] if log else 'see ' + str(folder)}")
        with contextlib.suppress(OSError), socket.create_connection((dial_host(host), port), timeout=0.5):
            if owns_listener(proc.pid, port) is False:
                stop_group(proc)
                raise UserError(f"another process listens on port {port}: not the proxy this server started")
            return proc
        time.sleep(0.2)
    stop_group(proc)
    raise UserError(f"nginx did not listen on {host}:{port} within 30 s (see {folder / 'error.log'})")


def post(url: str, tls: ServerTLS | None, body: bytes = b"") -> tuple[int, dict[str, str]]:
    """POST `body` to `url` (the CA of `tls` trusted): (status, headers)."""
    import httpx

    verify: ssl.SSLContext | bool = ssl.create_default_context(cafile=str(tls.ca)) if tls else False
    with httpx.Client(verify=verify, timeout=10) as client:
        reply = client.post(url, content=body, headers={"Content-Type": "application/protobuf"})
        return reply.status_code, {k.lower(): v for k, v in reply.headers.items()}


def check_proxy(dial: str, port: int, tls: ServerTLS | None) -> None:
    """Fail unless the sites' port refuses the Control API and passes the Fleet API."""
    import httpx

    base = f"{'https' if tls else 'http'}://{f'[{dial}]' if ':' in dial else dial}:{port}"
    try:
        status, headers = post(f"{base}/v1/control/list-runs", tls)
        if status != 403 or DENIED.lower() not in headers:
            raise UserError(f"the proxy on port {port} let a Control API request through (HTTP {status})")
        status, headers = post(base + fleet_routes()[0], tls)
    except httpx.HTTPError as e:
        raise UserError(f"cannot reach the proxy on {dial}:{port}: {e}") from None
    if DENIED.lower() in headers or status in (502, 503, 504):
        raise UserError(f"the proxy on port {port} does not reach the SuperLink's Fleet API (HTTP {status})")
