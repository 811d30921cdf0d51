"""A private network for Flower's local APIs, so that other users of the machine cannot reach them.

Flower 1.42 serves the SuperLink's Control and ServerAppIo APIs and the SuperNode's ClientAppIo
API over plain TCP with no account check: on a loopback port, anyone logged in on the machine
could start runs, take the ServerApp's task (and with it the sites' updates) or feed a site's
ClientApp. Here those ports live in a network namespace of their own (created inside a user
namespace, so no root is needed where the kernel allows unprivileged user namespaces). The only
ways in are a Unix socket in a folder that only this user (and, as root, nginx's workers) may
enter, and `setns` from a process of the namespace's owner (`entering`). A second user has no
route to the ports and no permission on the socket.

`python -m shared.base.private_net` is the namespace's first process: it creates the namespace and
then relays between a Unix socket and a TCP address, inside to outside or outside to inside:

    python -m shared.base.private_net --listen-unix SOCKET --to-tcp 127.0.0.1:PORT    # nginx -> SuperLink
    python -m shared.base.private_net --listen-tcp 127.0.0.1:PORT --to-unix SOCKET    # SuperNode -> out

`--peers-of PIDFILE` lets a Unix socket's caller through only when it is a child of the process whose
pid the file holds, and that process is this user's: nginx's workers, whose master writes the file.
The socket's permissions alone cannot tell them apart from anything else that runs as their user
(nobody, when the server runs as root).
`--per-address N` makes a TCP listener the door in front of a server that counts its callers too
late (nginx counts a connection only once its request header arrived): more than N connections
at once from one address, or `--max-connections` in all, are closed as they are accepted; with
`--proxy-protocol` each connection it passes on starts with a PROXY protocol v1 line naming the
caller, and it ends once the server's side ends. `--exit-with PID` ends the relay when process PID does.
With `--outside` it creates no namespace (the relay back out, run by the site in its own network).
With `--probe` it creates the namespace and exits: 0 where this system allows it, else `UNAVAILABLE`.
`--connect-only HOST:PORT` makes a relay an HTTP proxy for that one address: it answers a
`CONNECT` to it (and only to it) and passes anything else through to it unchanged.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import fcntl
import os
import resource
import signal
import socket
import struct
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from shared.base.processes import python_module

CLONE_NEWUSER, CLONE_NEWNET = 0x10000000, 0x40000000  # linux/sched.h
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1  # linux/sockios.h, linux/if.h
CHUNK = 1 << 16
READY = "ready"  # the line the relay prints once it listens
UNAVAILABLE = 3  # its exit code when it cannot create the namespace
NO_NAMESPACE = "private_net: cannot create a private network here"  # its message then, before the reason


class Unavailable(OSError):
    """This system does not let this user create the namespace (a container's seccomp profile,
    `kernel.unprivileged_userns_clone=0`, an AppArmor rule)."""


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def make_private() -> None:
    """Move this (single-threaded) process into a new user and network namespace: same user and
    group ids inside, only a loopback interface, brought up."""
    uid, gid = os.geteuid(), os.getegid()
    if _libc().unshare(CLONE_NEWUSER | CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise Unavailable(err, f"unshare(user, net): {os.strerror(err)}")
    try:
        Path("/proc/self/setgroups").write_text("deny")  # the kernel's condition for an unprivileged gid_map
        Path("/proc/self/uid_map").write_text(f"{uid} {uid} 1")
        Path("/proc/self/gid_map").write_text(f"{gid} {gid} 1")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            request = struct.pack("16sH14x", b"lo", 0)
            flags = struct.unpack("16sH14x", fcntl.ioctl(s, SIOCGIFFLAGS, request))[1]
            fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | IFF_UP))
    except OSError as e:
        raise Unavailable(e.errno or 0, f"setting up the namespace: {e.strerror or e}") from None


def entering(pid: int) -> Callable[[], None]:
    """A `preexec_fn` that moves the child into the user and network namespace of process `pid`
    (which must be ours), before it runs anything."""
    user, net = f"/proc/{pid}/ns/user", f"/proc/{pid}/ns/net"

    def enter() -> None:
        libc = _libc()
        for path, kind in ((user, CLONE_NEWUSER), (net, CLONE_NEWNET)):
            fd = os.open(path, os.O_RDONLY)
            try:
                if libc.setns(fd, kind) != 0:
                    raise OSError(ctypes.get_errno(), f"setns {path}")
            finally:
                os.close(fd)

    return enter


def start_relay(args: list[str], log: Path, **popen) -> subprocess.Popen:
    """Start `python -m shared.base.private_net ARGS` (its complaints appended to `log`) and wait until it
    listens. Unavailable when it cannot create its namespace here; OSError when it fails otherwise."""
    with open(log, "ab") as sink:
        proc = subprocess.Popen(
            [*python_module("shared.base.private_net"), *args],
            stdout=subprocess.PIPE,
            stderr=sink,
            text=True,
            start_new_session=True,
            **popen,
        )
    assert proc.stdout is not None
    ready = proc.stdout.readline().strip() == READY
    proc.stdout.close()
    if ready:
        return proc
    code = proc.wait()
    lines = log.read_text(errors="replace").strip().splitlines()
    message = lines[-1].split(": ", 1)[-1] if lines else f"exited with code {code}"
    if code == UNAVAILABLE:
        raise Unavailable(0, message)
    raise OSError(0, message)


def can_make_private() -> str | None:
    """None where this user may create the namespace here; else why not (tried in a child process:
    `unshare` would move the caller itself, and refuses a process with threads)."""
    out = subprocess.run(
        [*python_module("shared.base.private_net"), "--probe"], capture_output=True, text=True, timeout=60
    )
    if out.returncode == 0:
        return None
    lines = out.stderr.strip().splitlines()
    return lines[-1].removeprefix(f"{NO_NAMESPACE}: ") if lines else f"the probe exited with code {out.returncode}"


def address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Copy one direction until its end; a side that resets ends it the same way (the other sees EOF)."""
    with contextlib.suppress(ConnectionError, OSError):
        while data := await reader.read(CHUNK):
            writer.write(data)
            await writer.drain()
    with contextlib.suppress(OSError, RuntimeError):
        if writer.can_write_eof():
            writer.write_eof()


async def _first_request(reader: asyncio.StreamReader) -> bytes:
    """The request head an HTTP client sends first (up to its blank line), or what came before EOF."""
    try:
        return await reader.readuntil(b"\r\n\r\n")
    except asyncio.IncompleteReadError as e:
        return e.partial
    except asyncio.LimitOverrunError:
        return await reader.read(CHUNK)


def parent_pid(pid: int) -> int:
    """The parent of process `pid` (/proc/PID/stat's fourth field; the name in parentheses may hold spaces)."""
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def child_of_master(peer: int, pidfile: Path) -> bool:
    """Whether process `peer` is a child of the process named in `pidfile`, which runs as this user."""
    try:
        master = int(pidfile.read_text().strip())
        return parent_pid(peer) == master and os.stat(f"/proc/{master}").st_uid == os.geteuid()
    except (OSError, ValueError, IndexError):
        return False


PEERCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid (linux/socket.h)
LOGGED_REFUSALS = 10  # a flood of refused callers must not fill the log


@dataclass
class Door:
    """What a TCP listener in front of a server admits: at most `per_address` connections from one
    address and `total` in all, each announced with a PROXY protocol line when `proxy_protocol`."""

    per_address: int
    total: int
    proxy_protocol: bool
    open: dict[str, int] = field(default_factory=dict)

    def enter(self, address: str) -> bool:
        if self.open.get(address, 0) >= self.per_address or sum(self.open.values()) >= self.total:
            return False
        self.open[address] = self.open.get(address, 0) + 1
        return True

    def leave(self, address: str) -> None:
        self.open[address] -= 1
        if not self.open[address]:
            del self.open[address]


def proxy_line(writer: asyncio.StreamWriter) -> bytes:
    """The PROXY protocol v1 line for this TCP connection (caller, then the address it dialled)."""
    src, dst = writer.get_extra_info("peername"), writer.get_extra_info("sockname")
    family = "TCP6" if ":" in src[0] else "TCP4"
    return f"PROXY {family} {src[0]} {dst[0]} {src[1]} {dst[1]}\r\n".encode()


class Relay:
    """Accept on one side, connect to the other, pass bytes both ways until either side closes."""

    def __init__(
        self,
        connect: Callable,
        connect_only: tuple[str, int] | None = None,
        peers_of: Path | None = None,
        door: Door | None = None,
    ) -> None:
        self.connect = connect
        self.connect_only = connect_only
        self.peers_of = peers_of
        self.door = door
        self.refused = 0

    def admits(self, writer: asyncio.StreamWriter) -> bool:
        """Whether the caller on this Unix socket may pass (`--peers-of`): closed unanswered otherwise."""
        if self.peers_of is None:
            return True
        sock = writer.get_extra_info("socket")
        pid, uid, _ = PEERCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, PEERCRED.size))
        if child_of_master(pid, self.peers_of):
            return True
        self.refused += 1
        if self.refused <= LOGGED_REFUSALS:
            print(f"private_net: refused process {pid} (uid {uid}): not a child of {self.peers_of}", file=sys.stderr)
        writer.close()
        return False

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.door is None:
            await self.relay(reader, writer)
            return
        address = writer.get_extra_info("peername")[0]
        if not self.door.enter(address):  # dropped at once: a reset costs neither side a wait
            writer.transport.abort()
            return
        try:
            await self.relay(reader, writer)
        finally:
            self.door.leave(address)

    async def relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        head, tunnel = b"", False
        if not self.admits(writer):
            return
        try:
            if self.connect_only is not None:
                head = await _first_request(reader)
                if head.startswith(b"CONNECT "):
                    target = head.split(b" ", 2)[1].decode(errors="replace")
                    if address(target) != self.connect_only:
                        writer.write(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\n\r\n")
                        await writer.drain()
                        writer.close()
                        return
                    head, tunnel = b"", True
            up_reader, up_writer = await self.connect()
        except (OSError, argparse.ArgumentTypeError):
            # closed unanswered: the caller sees the server go away (a protocol error that Flower's
            # HTTP client retries, as it retries a refused connection), not a proxy's 502 (fatal to it)
            writer.close()
            return
        if tunnel:
            writer.write(b"HTTP/1.1 200 Connection established\r\n\r\n")
        if self.door is not None and self.door.proxy_protocol:
            head = proxy_line(writer) + head
        up_writer.write(head)
        if self.door is None:
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        else:  # the server's end ends the connection: a caller that sends nothing more is not held open
            upload = asyncio.ensure_future(_pipe(reader, up_writer))
            await _pipe(up_reader, writer)
            upload.cancel()
        for w in (writer, up_writer):
            with contextlib.suppress(OSError):
                w.close()


async def serve(args: argparse.Namespace) -> None:
    if args.to_tcp:
        host, port = args.to_tcp
        connect = lambda: asyncio.open_connection(host, port)  # noqa: E731
    else:
        connect = lambda: asyncio.open_unix_connection(args.to_unix)  # noqa: E731
    door = None
    if args.per_address:
        door = Door(args.per_address, args.max_connections or 2**31, args.proxy_protocol)
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # two descriptors per connection held
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    relay = Relay(connect, args.connect_only, Path(args.peers_of) if args.peers_of else None, door)
    if args.exit_with:
        watch = os.pidfd_open(args.exit_with)  # readable once that process has ended
        asyncio.get_running_loop().add_reader(watch, lambda: os._exit(0))
    if args.listen_unix:
        old = os.umask(0o117)  # the socket: its owner and group (nginx's workers, as root) may connect
        try:
            server = await asyncio.start_unix_server(relay.handle, args.listen_unix)
        finally:
            os.umask(old)
    else:
        host, port = args.listen_tcp
        server = await asyncio.start_server(relay.handle, host, port)
    print(READY, flush=True)
    async with server:
        await server.serve_forever()


def _remove(socket_path: str | None) -> None:
    """The relay's socket, and its folder when that is left empty (a folder made for it)."""
    if socket_path:
        with contextlib.suppress(OSError):
            Path(socket_path).unlink()
            Path(socket_path).parent.rmdir()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m shared.base.private_net", description=__doc__.split("\n\n")[0])
    side = p.add_mutually_exclusive_group()
    side.add_argument("--probe", action="store_true", help="create the namespace and exit (0: this system allows it)")
    side.add_argument("--listen-unix", metavar="SOCKET", help="accept on this Unix socket")
    side.add_argument("--listen-tcp", metavar="HOST:PORT", type=address, help="accept on this TCP address")
    to = p.add_mutually_exclusive_group()
    to.add_argument("--to-tcp", metavar="HOST:PORT", type=address, help="connect each caller to this TCP address")
    to.add_argument("--to-unix", metavar="SOCKET", help="connect each caller to this Unix socket")
    p.add_argument("--connect-only", metavar="HOST:PORT", type=address, help="be an HTTP proxy for this address only")
    p.add_argument(
        "--peers-of", metavar="PIDFILE", help="on a Unix socket, admit only children of the process PIDFILE names"
    )
    p.add_argument("--per-address", type=int, metavar="N", help="a TCP listener admits N connections per address")
    p.add_argument("--max-connections", type=int, metavar="N", help="with --per-address: N connections in all")
    p.add_argument("--proxy-protocol", action="store_true", help="with --per-address: a PROXY v1 line first")
    p.add_argument("--exit-with", type=int, metavar="PID", help="end when process PID ends")
    p.add_argument("--outside", action="store_true", help="stay in this network (create no namespace)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.probe and (not (args.listen_unix or args.listen_tcp) or not (args.to_tcp or args.to_unix)):
        parser.error("give --probe, or one of --listen-unix/--listen-tcp and one of --to-tcp/--to-unix")

    def stop(*_) -> None:  # at once: open connections end with the process (there is nothing to flush)
        _remove(args.listen_unix)
        os._exit(0)

    signal.signal(signal.SIGTERM, stop)  # what stop_group and the parent's death (PR_SET_PDEATHSIG) send
    if not args.outside:
        try:
            make_private()
        except Unavailable as e:
            print(f"{NO_NAMESPACE}: {e.strerror}", file=sys.stderr)
            return UNAVAILABLE
    if args.probe:
        return 0
    try:
        asyncio.run(serve(args))
    except OSError as e:
        print(f"private_net: {e.strerror or e}", file=sys.stderr)
        return 1
    finally:
        _remove(args.listen_unix)
    return 0


if __name__ == "__main__":
    sys.exit(main())
