"""Registering the sites' public keys with the SuperLink (`flwr supernode register`).

With TLS on, the SuperLink authenticates every SuperNode: only registered keys may join.
Registrations live in the SuperLink's database (`RUN_DIR/superlink.db`); `RUN_DIR/sites.json`
remembers which keys (by fingerprint) are in there, so a resumed run does not register again.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import serialization

from shared.base.errors import UserError
from shared.federation.transport import load_site_public_key


@dataclass(frozen=True)
class SiteKey:
    name: str  # the file's stem: sites/NAME.pub
    path: Path
    fingerprint: str  # sha256 of the key's OpenSSH encoding

    @classmethod
    def load(cls, path: Path) -> SiteKey:
        key = load_site_public_key(path)
        blob = key.public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH)
        return cls(Path(path).stem, Path(path).resolve(), hashlib.sha256(blob).hexdigest())


def load_site_keys(paths: list[Path]) -> list[SiteKey]:
    keys = [SiteKey.load(p) for p in paths]
    for seen, key in enumerate(keys):
        twin = next((k for k in keys[:seen] if k.fingerprint == key.fingerprint or k.name == key.name), None)
        if twin is not None:
            raise UserError(f"--site-key {key.path} repeats {twin.path} (every site needs its own key and file name)")
    return keys


def registered(run_dir: Path) -> dict[str, str]:
    """fingerprint -> site name of the keys already registered in this run's SuperLink database."""
    path = run_dir / "sites.json"
    if not (path.is_file() and (run_dir / "superlink.db").is_file()):
        return {}
    return json.loads(path.read_text())


def missing(run_dir: Path, keys: list[SiteKey]) -> list[SiteKey]:
    done = registered(run_dir)
    return [k for k in keys if k.fingerprint not in done]


def register(keys: list[SiteKey], env: dict[str, str], run_dir: Path, popen: dict | None = None) -> None:
    """Register `keys` with the SuperLink of the `local` connection in env's FLWR_HOME (all at once; each
    `flwr` started with the Popen keywords `popen`); a key that is already there counts as registered.
    Records every success in RUN_DIR/sites.json."""
    flwr = str(Path(sys.executable).with_name("flwr"))
    calls = [
        (
            key,
            subprocess.Popen(
                [flwr, "supernode", "register", str(key.path), "local", "--name", key.name, "--format", "json"],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                env=env,
                **(popen or {}),
            ),
        )
        for key in keys
    ]
    done, failed = registered(run_dir), []
    for key, call in calls:
        out, _ = call.communicate(timeout=120)
        try:
            reply = json.loads(out)
        except json.JSONDecodeError:
            lines = out.strip().splitlines()
            reply = {"success": False, "error-message": lines[-1] if lines else f"flwr exited {call.returncode}"}
        message = " ".join(str(reply.get("error-message", "")).split())
        if reply.get("success") or "already in use" in message:
            done[key.fingerprint] = key.name
        else:
            failed.append(f"{key.path}: {message}")
    tmp = run_dir / ".sites.json.tmp"
    tmp.write_text(json.dumps(done, indent=2))
    tmp.replace(run_dir / "sites.json")
    if failed:
        raise UserError(f"registering site keys failed: {'; '.join(failed)}")
