"""Running one federation of the comparison as real processes on 127.0.0.1.

Exactly what a user would start by hand: one `server` process and one `client` process per
site, each its own OS process talking through Flower's SuperLink and SuperNodes.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

from shared.errors import UserError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_federation(path: Path, preset: str, rounds: int, sites: list[str], round_timeout: float) -> Path:
    text = (f'preset = "{preset}"\nrounds = {rounds}\nclients = {len(sites)}\nmin_clients = {len(sites)}\n'
            f'round_timeout = {round_timeout}\neval_every = 0\nsites = [{", ".join(repr(s).replace(chr(39), chr(34)) for s in sites)}]\n')
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def run_federation(name: str, sites: list[str], preset: str, rounds: int, data_dir: Path, run_dir: Path,
                   ycb_root: str | None, round_timeout: float, log_path: Path) -> Path:
    """Run (or resume) the federation; returns the final round's checkpoint."""
    bindir = Path(sys.executable).parent
    final = run_dir / "rounds" / f"round-{rounds:04d}.safetensors"
    if final.exists() and final.with_suffix(".json").exists():
        return final
    fed = write_federation(run_dir.parent / f"{name}.toml", preset, rounds, sites, round_timeout)
    port = free_port()
    resume = (run_dir / "rounds").is_dir() and any((run_dir / "rounds").glob("round-*.json"))
    server_cmd = [str(bindir / "server"), "--port", str(port)]
    server_cmd += ["--resume", str(run_dir)] if resume else ["--federation", str(fed), "--run-dir", str(run_dir)]
    extra = ["--ycb-root", ycb_root] if ycb_root else []
    with open(log_path, "ab") as log:
        server = subprocess.Popen(server_cmd, stdout=log, stderr=subprocess.STDOUT)
        clients = [subprocess.Popen([str(bindir / "client"), "--scenario", site, "--seed", "0", "--superlink",
                                     f"127.0.0.1:{port}", "--data-dir", str(data_dir), "--port", str(free_port()), *extra],
                                    stdout=log, stderr=subprocess.STDOUT) for site in sites]
        try:
            code = server.wait()
        finally:
            for proc in [server, *clients]:
                if proc.poll() is None:
                    proc.terminate()
            for proc in [server, *clients]:
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    if code != 0 or not final.exists():
        raise UserError(f"the {name} federation did not complete (server exit code {code}); see {log_path}")
    return final
