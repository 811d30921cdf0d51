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

nginx counts a connection against its per-address limit only once the request's header has
arrived: connections that stay in the TLS handshake, send nothing, or idle between requests are
not counted, so one address could hold all of nginx's connections. So the sites' port itself is a
door in front of nginx (shared/base/private_net.py's relay with `--per-address`): it admits
`PER_ADDRESS` connections at once from one address (`DOOR_CONNECTIONS` in all) and drops the rest
as they are accepted, and hands each to nginx on a Unix socket with a PROXY protocol line, from
which nginx takes the caller's address for its own limits and logs. nginx bounds each phase of a
connection: the handshake and the header (`HEADER_TIMEOUT_S`; nginx 1.22 times the TLS handshake
with the header's timer), a body (`BODY_TIMEOUT_S` between reads), the keep-alive idle time and the
requests and lifetime of a kept connection.

With TLS the SuperLink checks each request's signature, but only once it has read and parsed the
whole body. So nginx refuses (403) a request whose three signature headers cannot be Flower's
(`SIGNATURE_SHAPES`: a made-up value never reaches the SuperLink), and bounds what a caller without
a key costs before that check: a request other than push-object carries at most `SMALL_BODY`, kept
in memory, and push-objects (up to the body cap, buffered on disk until whole) are at most
`PUSHES_PER_ADDRESS` at once from one address. One address thus holds at most PER_ADDRESS x
SMALL_BODY of nginx's memory (16 MiB) and PUSHES_PER_ADDRESS x the body cap of its disk (44 MiB at
11 MiB), and the SuperLink parses at most that many of its big bodies at once. A well-formed
signature by a key no site has still reaches the SuperLink, within those bounds.

`check_proxy` proves it before any site is let in: a Control API request through the proxy is
refused, made-up signature headers are refused, and a request on each Fleet route with a real
signature by a throwaway key reaches the SuperLink's signature check there (HTTP 401).
"""

from __future__ import annotations

import ipaddress
import math
import os
import shutil
import ssl
import subprocess
import sys
import time
from pathlib import Path

from shared.base.errors import UserError
from shared.base.files import atomic_write_text
from shared.base.processes import owns_listener, stop_group, tied_to_parent
from shared.federation.transport import ServerTLS, accepts_connections, cert_names, dial_host, load_certificate

UPSTREAM_HOST = "127.0.0.1"
DENIED = "X-Fedgrasp-Proxy"  # the header nginx adds to its own refusals (never on the SuperLink's replies)
# Limits that fit the real traffic. The SuperLink reads a whole body into memory before Flower checks
# the node's signature, so the body cap is what bounds an unauthenticated client's cost there:
CHUNK = 5 * 2**20  # flwr 1.42 splits arrays into objects of at most this (FLWR_PRIVATE_MAX_ARRAY_CHUNK_SIZE)
MAX_BODY = f"{(2 * CHUNK + 2**20) // 2**20}m"  # a push-object: one chunk, framed; twice over plus 1 MiB of slack
BODY_BUFFER = "256k"  # a body up to this stays in nginx's memory; past it, it is buffered in client_body/ on disk
SMALL_BODY = BODY_BUFFER  # every Fleet request but push-object is small (a message's metadata and object ids,
# a key, a node id): it never reaches the disk, and one address holds at most PER_ADDRESS of them in memory
PUSH_OBJECT = "push-object"  # the one route with big bodies (an object: one chunk, or SecAgg+'s masked record)
PUSHES_PER_ADDRESS = 4  # push-objects from one address at once, buffered whole on disk before the SuperLink
# reads them: flwr 1.42's SuperNode pushes 2 at a time (FLWR_PRIVATE_MAX_CONCURRENT_OBJ_PUSHES), so 2 sites
# behind one address; one more waits for a 503, which Flower's SuperNode retries (supercore/retry/http_retry.py)
HEADER_TIMEOUT_S = 10  # a request's headers must arrive within this (one SuperNode request is small)
BODY_TIMEOUT_S = 30  # between two reads of a body: a slow upload is cut off, not held open
UPSTREAM_TIMEOUT_S = 120  # flwr 1.42's pull-messages answers at once; a minute or two covers a big push
PER_ADDRESS = 64  # connections from one address at once: a SuperNode keeps a few; 600 slow ones are refused
WORKER_CONNECTIONS = 4096  # client and upstream connections together, so 600 slow ones do not starve a site
DOOR_CONNECTIONS = WORKER_CONNECTIONS // 2 - 64  # the door's total: each admitted one may take two of nginx's
# nginx's "combined" format (with the caller's address from the door, behind one) and then each request's
# bytes on the wire, both ways, and when it ended: what server/wire_log.py counts per round
WIRE_LOG = (
    """log_format wire '{address} - $remote_user [$time_local] "$request" $status $body_bytes_sent """
    """"$http_referer" "$http_user_agent" $request_length $bytes_sent $msec';"""
)
KEEPALIVE_S = 15  # a kept connection idle this long is closed (a SuperNode polls 4 times a second)
SIGNED = ("flwr-public-key", "flwr-signature", "flwr-timestamp")  # flwr 1.42's SuperNode signs every request
# What the three can be (flwr 1.42 supernode/node_auth_http_interceptor.py): the base64 of the node's public
# key as PEM (always this prefix: "-----BEGIN PUBLIC KEY-----\n"; P-256 to P-521: 240 to 360 characters),
# the base64 of an ECDSA signature in DER (a SEQUENCE: "M"; 96 to 188 characters) and an ISO time in UTC.
# `check_proxy` signs with Flower's own functions, so a Flower that changes them is caught at start.
SIGNATURE_SHAPES = {
    "flwr-public-key": "^LS0tLS1CRUdJTiBQVUJMSUMgS0VZLS0tLS0K[A-Za-z0-9+/]{150,400}={0,2}$",
    "flwr-signature": "^M[A-Za-z0-9+/]{60,250}={0,2}$",
    "flwr-timestamp": "^[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\\.[0-9]{1,6})?\\+00:00$",
}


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


def signature_maps() -> str:
    """nginx maps: $flwr_signed is 1 when all three of Flower's signature headers have their shapes."""
    names = [f"$flwr_{h[5:].replace('-', '_')}_ok" for h in SIGNED]
    maps = [
        f'map $http_{h.replace("-", "_")} {name} {{ "~{SIGNATURE_SHAPES[h]}" 1; default 0; }}'
        for h, name in zip(SIGNED, names, strict=True)
    ]
    return "\n  ".join([*maps, f'map "{"".join(names)}" $flwr_signed {{ "111" 1; default 0; }}'])


def tls_blocks(tls: ServerTLS | None, listen: str) -> tuple[str, str, str]:
    """nginx.conf's TLS parts: the listening side, the upstream check, the refusal of unsigned requests."""
    server_tls = upstream_tls = unsigned = ""
    if tls:
        server_tls = (
            f"listen {listen} ssl;\n    ssl_certificate {quoted(tls.cert)};\n"
            f"    ssl_certificate_key {quoted(tls.key)};\n"
            "    ssl_protocols TLSv1.2 TLSv1.3;"
        )
        name = upstream_name(tls)
        if name is None:
            raise UserError(
                f"--tls-cert {tls.cert} names only IP addresses; the proxy verifies the SuperLink by a DNS name "
                "(add one, e.g. localhost: deploy/certs.py does)"
            )
        upstream_tls = (
            "proxy_ssl_protocols TLSv1.2 TLSv1.3;\n      proxy_ssl_verify on;"
            f"\n      proxy_ssl_trusted_certificate {quoted(tls.ca)};"
            f"\n      proxy_ssl_name {name};\n      proxy_ssl_server_name on;"
        )
        # with TLS the SuperLink authenticates every site: a request without Flower's signature headers,
        # or with ones that cannot be a signature, would only be refused there, after its body was read;
        # refuse it here for nothing (`signature_maps`)
        unsigned = f"\n      if ($flwr_signed = 0) {{ add_header {DENIED} unsigned always; return 403; }}"
    else:
        server_tls = f"listen {listen};"
    return server_tls, upstream_tls, unsigned


def upstream_address(upstream: int | Path) -> str:
    """nginx's name for the SuperLink: a loopback port, or the Unix socket into its private network."""
    return f"unix:{quoted(str(upstream))[1:-1]}:" if isinstance(upstream, Path) else f"{UPSTREAM_HOST}:{upstream}"


def phase_limits() -> str:
    """nginx's bound on each phase of a connection: handshake and header, body, keep-alive, upstream."""
    return "\n  ".join(
        [
            f"client_header_timeout {HEADER_TIMEOUT_S}s;  # from accept: nginx 1.22 times the TLS handshake with it",
            f"client_body_timeout {BODY_TIMEOUT_S}s;",
            f"send_timeout {UPSTREAM_TIMEOUT_S}s;",
            f"keepalive_timeout {KEEPALIVE_S}s;",
            "keepalive_requests 1000;",
            "keepalive_time 1h;",
            "reset_timedout_connection on;  # a timed-out connection's buffers are freed at once, not lingered on",
            "proxy_connect_timeout 10s;",
            f"proxy_read_timeout {UPSTREAM_TIMEOUT_S}s;",
            f"proxy_send_timeout {UPSTREAM_TIMEOUT_S}s;",
        ]
    )


def nginx_conf(
    folder: Path,
    host: str,
    port: int,
    upstream: int | Path,
    tls: ServerTLS | None,
    max_body: str = MAX_BODY,
    door: Path | None = None,
) -> str:
    """nginx.conf for the proxy: state under `folder`, listening on host:port, or behind the door on
    the Unix socket `door` (the caller's address from its PROXY protocol line). Upstream, the
    SuperLink's certificate is verified against the CA and one of its DNS names; a certificate with
    addresses alone is verified by nobody there (the SuperLink's loopback port was checked to be its own)."""
    listen = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    real_ip, address = "", "$remote_addr"
    if door is not None:  # the caller's address comes in the door's PROXY line, also for requests never read whole
        listen = f"unix:{quoted(door)[1:-1]} proxy_protocol"
        real_ip, address = "set_real_ip_from unix:;\n  real_ip_header proxy_protocol;\n  ", "$proxy_protocol_addr"
    real_ip += WIRE_LOG.format(address=address) + "\n  "
    scheme = "https" if tls else "http"
    server_tls, upstream_tls, unsigned = tls_blocks(tls, listen)
    maps = signature_maps() if tls else ""
    fleet = fleet_locations(f"{scheme}://{upstream_address(upstream)}", f"{unsigned}\n      {upstream_tls}", max_body)
    temp = "\n  ".join(f"{kind}_temp_path {quoted(temp_folder(folder) / kind)};" for kind in TEMP_KINDS)
    workers = worker_user()
    user = f"user {workers[2]} {workers[3]};\n" if workers is not None else ""
    return f"""# written by fedgrasp's server (server/proxy.py) for this run; rewritten at every start
{user}worker_processes 1;
worker_rlimit_nofile {2 * WORKER_CONNECTIONS + 64};
pid {quoted(folder / PID_FILE)};
error_log {quoted(folder / "error.log")} warn;
events {{ worker_connections {WORKER_CONNECTIONS}; }}
http {{
  {real_ip}access_log {quoted(folder / "access.log")} wire;
  {temp}
  {maps}
  limit_conn_zone $binary_remote_addr zone=per_address:1m;
  limit_conn_zone $binary_remote_addr zone=pushes:1m;
  limit_conn per_address {PER_ADDRESS};
  limit_conn_status 429;
  client_body_buffer_size {BODY_BUFFER};
  {phase_limits()}
  proxy_request_buffering on;  # a body is read whole (within the limits) before the SuperLink sees it
  proxy_buffering off;
  server_tokens off;
  server {{
    {server_tls}
    {fleet}
    location / {{
      add_header {DENIED} denied always;
      return 403;
    }}
  }}
}}
"""


def fleet_locations(upstream: str, checks: str, max_body: str) -> str:
    """nginx locations for the Fleet API's routes, each passed to its fixed path: push-object with bodies
    up to `max_body` and `PUSHES_PER_ADDRESS` at once per address, the others with small bodies only.
    The route is a named capture: the signature maps' regexes, evaluated after the location matched,
    overwrite the numbered ones ($1 would then pass a wrong path)."""
    routes = fleet_routes()
    prefix = routes[0].rsplit("/", 1)[0]
    small = "|".join(r.rsplit("/", 1)[1] for r in routes if not r.endswith("/" + PUSH_OBJECT))
    common = (
        f"limit_except POST {{ deny all; }}{checks}\n      proxy_http_version 1.1;\n      proxy_set_header Host $host;"
    )
    return f"""location = {prefix}/{PUSH_OBJECT} {{
      client_max_body_size {max_body};
      limit_conn per_address {PER_ADDRESS};
      limit_conn pushes {PUSHES_PER_ADDRESS};
      limit_conn_status 503;
      proxy_pass {upstream}{prefix}/{PUSH_OBJECT};
      {common}
    }}
    location ~ ^{prefix}/(?<route>{small})$ {{
      client_max_body_size {SMALL_BODY};
      proxy_pass {upstream}{prefix}/$route;
      {common}
    }}"""


TEMP_KINDS = ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
PID_FILE = "nginx.pid"  # the master's pid: the SuperLink's socket admits its children only (server/private_link.py)


def proxy_pid_file(run_dir: Path) -> Path:
    """Where the proxy of the run in `run_dir` writes its master's pid."""
    return (run_dir / "proxy").resolve() / PID_FILE


def temp_folder(folder: Path) -> Path:
    """Where the workers buffer bodies: under `folder`, or as root (workers are nobody, who may not
    pass through a run directory under a 0700 home) a folder of nobody's own in the system's
    temporary directory, named after the run's proxy folder so a restart finds it again."""
    if worker_user() is None:
        return folder
    import hashlib
    import tempfile

    key = hashlib.sha256(str(folder).encode()).hexdigest()[:16]
    path = Path(tempfile.gettempdir()) / f"fedgrasp-nginx-{key}"
    path.mkdir(mode=0o711, exist_ok=True)
    if path.is_symlink() or path.stat().st_uid != 0:
        raise UserError(f"{path} exists and is not this server's (remove it)")
    path.chmod(0o711)  # root's, not listable; the workers pass through to their own 0700 folders
    return path


def worker_user() -> tuple[int, int, str, str] | None:
    """As root, nginx's workers drop to an unprivileged user (they parse what anyone sends): nobody and
    its group, named explicitly (builds differ in their default); None when we are not root."""
    if os.geteuid() != 0:
        return None
    import grp
    import pwd

    try:
        nobody = pwd.getpwnam("nobody")
        return nobody.pw_uid, nobody.pw_gid, nobody.pw_name, grp.getgrgid(nobody.pw_gid).gr_name
    except KeyError:  # no such user here: nginx's own default applies (and says so if it cannot)
        return None


def quoted(path: Path | str) -> str:
    """A path as one nginx token: double-quoted, so a space or `;` in a run directory stays part of it."""
    text = str(path)
    if any(c in text for c in '"\\\n\r$'):
        raise UserError(f"{text!r}: a path with a quote, backslash, newline or $ cannot be given to nginx")
    return f'"{text}"'


def secure_body_limit(float_parameters: int) -> str:
    """The body cap under SecAgg+: its masked update travels as one record of 64-bit integers per
    parameter, never chunked (flwr 1.42 secaggplus_mod), so one push carries 8 bytes per parameter."""
    return f"{max(int(MAX_BODY[:-1]), math.ceil((8 * float_parameters + 2 * 2**20) / 2**20))}m"


def door_socket(folder: Path) -> Path:
    """The Unix socket nginx listens on behind the door: in a folder of this user's alone under the
    system's temporary directory (a socket's path must fit in 108 bytes), named after the run's
    proxy folder so a restart finds it again."""
    import hashlib
    import tempfile

    path = Path(tempfile.gettempdir()) / f"fedgrasp-door-{hashlib.sha256(str(folder).encode()).hexdigest()[:16]}"
    path.mkdir(mode=0o700, exist_ok=True)
    if path.is_symlink() or path.stat().st_uid != os.geteuid():
        raise UserError(f"{path} exists and is not this server's (remove it)")
    path.chmod(0o700)
    (path / "nginx.sock").unlink(missing_ok=True)  # a stale one would fail nginx's bind
    return path / "nginx.sock"


def start_door(run_dir: Path, host: str, port: int, door: Path, nginx: subprocess.Popen) -> subprocess.Popen:
    """The sites' port: the relay that admits `PER_ADDRESS` connections per address and passes them to
    nginx on `door`; it ends when nginx does (and with this process)."""
    from shared.base.private_net import start_relay

    listen = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    args = ["--outside", "--listen-tcp", listen, "--to-unix", str(door), "--per-address", str(PER_ADDRESS)]
    args += ["--max-connections", str(DOOR_CONNECTIONS), "--proxy-protocol", "--exit-with", str(nginx.pid)]
    try:
        return start_relay(args, run_dir / "proxy-door.log", **tied_to_parent())
    except OSError as e:
        raise UserError(f"the proxy cannot listen on {host}:{port}: {e.strerror or e}") from None


def start_proxy(
    run_dir: Path, host: str, port: int, upstream: int | Path, tls: ServerTLS | None, max_body: str = MAX_BODY
) -> subprocess.Popen:
    """nginx in the foreground, tied to this process, behind the door on host:port (checked: its own).
    Stopping nginx stops the door."""
    folder = (run_dir / "proxy").resolve()
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    conf, door = folder / "nginx.conf", door_socket(folder)
    atomic_write_text(conf, nginx_conf(folder, host, port, upstream, tls, max_body, door))
    (folder / PID_FILE).unlink(missing_ok=True)  # a dead master's pid: its number may be another's by now
    temp = temp_folder(folder)
    for kind in TEMP_KINDS:  # bodies past BODY_BUFFER are written here by the workers
        (temp / kind).mkdir(mode=0o700, exist_ok=True)
        if (workers := worker_user()) is not None:
            os.chown(temp / kind, workers[0], workers[1])
    for name in ("access.log", "error.log"):  # nginx appends to a log it finds and keeps its mode
        (folder / name).touch(mode=0o600, exist_ok=True)
        (folder / name).chmod(0o600)
    proc = subprocess.Popen(
        [str(find_nginx()), "-p", str(folder), "-e", str(folder / "error.log"), "-c", str(conf), "-g", "daemon off;"],
        stdout=open(run_dir / "proxy.log", "ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        **tied_to_parent(),
    )
    try:
        wait_for_nginx(proc, folder, door)
        front = start_door(run_dir, host, port, door, proc)
        if not accepts_connections(dial_host(host), port) or owns_listener(front.pid, port) is False:
            raise UserError(f"another process listens on port {port}: not the proxy this server started")
    except BaseException:
        stop_group(proc)
        raise
    return proc


def wait_for_nginx(proc: subprocess.Popen, folder: Path, door: Path) -> None:
    """Until nginx listens on its Unix socket `door`; its last complaint if it exits first."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log = (folder / "error.log").read_text(errors="replace").strip().splitlines()
            raise UserError(f"nginx exited with code {proc.returncode}: {log[-1] if log else 'see ' + str(folder)}")
        if door.is_socket():
            return
        time.sleep(0.2)
    raise UserError(f"nginx did not listen within 30 s (see {folder / 'error.log'})")


def post(
    url: str, tls: ServerTLS | None, body: bytes = b"", headers: dict[str, str] | None = None
) -> tuple[int, dict[str, str]]:
    """POST `body` to `url` (the CA of `tls` trusted): (status, headers)."""
    import httpx

    verify: ssl.SSLContext | bool = ssl.create_default_context(cafile=str(tls.ca)) if tls else False
    with httpx.Client(verify=verify, timeout=10) as client:
        reply = client.post(url, content=body, headers={"Content-Type": "application/protobuf", **(headers or {})})
        return reply.status_code, {k.lower(): v for k, v in reply.headers.items()}


def throwaway_signature() -> dict[str, str]:
    """Flower's three signature headers, signed now with a fresh key, by flwr 1.42's own functions (as
    its SuperNode signs, supernode/node_auth_http_interceptor.py): what the proxy must pass."""
    from base64 import b64encode

    from flwr.supercore.date import now
    from flwr.supercore.primitives.asymmetric import generate_key_pairs, public_key_to_bytes, sign_message

    private, public = generate_key_pairs()
    stamp = now().isoformat()
    signature = b64encode(sign_message(private, stamp.encode("ascii"))).decode()
    key = b64encode(public_key_to_bytes(public)).decode()
    return dict(zip(SIGNED, (key, signature, stamp), strict=True))


def check_proxy(dial: str, port: int, tls: ServerTLS | None) -> None:
    """Fail unless the sites' port refuses the Control API and passes the Fleet API."""
    import httpx

    base = f"{'https' if tls else 'http'}://{f'[{dial}]' if ':' in dial else dial}:{port}"
    try:
        status, headers = post(f"{base}/v1/control/list-runs", tls)
        if status != 403 or DENIED.lower() not in headers:
            raise UserError(f"the proxy on port {port} let a Control API request through (HTTP {status})")
        if tls is not None:
            for forged in ({}, dict.fromkeys(SIGNED, "0")):
                status, headers = post(base + fleet_routes()[0], tls, headers=forged)
                if status != 403 or DENIED.lower() not in headers:
                    raise UserError(f"the proxy on port {port} let a request without Flower's signature through")
        # a signature of Flower's own making, by a key no site has, on every route: each reaches the
        # SuperLink's signature check, which refuses it with 401, as it should (a wrong path would be a 404)
        for route in fleet_routes():
            status, headers = post(base + route, tls, headers=throwaway_signature())
            if DENIED.lower() in headers or status != 401:
                raise UserError(f"the proxy on port {port} does not pass {route} to the SuperLink (HTTP {status})")
    except httpx.HTTPError as e:
        raise UserError(f"cannot reach the proxy on {dial}:{port}: {e}") from None
