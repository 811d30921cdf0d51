"""Running one federation of the comparison as real processes on 127.0.0.1.

Exactly what a user would start by hand: one `server` process and one `client` process per
site, each its own OS process talking through Flower's SuperLink and SuperNodes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from shared.base.errors import UserError
from shared.federation.file import Federation, save_federation
from shared.federation.privacy import Privacy
from shared.federation.transport import spare_loopback_port
from shared.studies.stages import Setup


def run_federation(
    setup: Setup,
    name: str,
    sites: list[str],
    views: int,
    data_dir: Path,
    run_dir: Path,
    log_path: Path,
    rounds: int | None = None,
    seed: int = 0,
    schedule: tuple[int, int] = (0, 0),
    privacy: Privacy = Privacy(),
    codec: str = "none",
) -> Path:
    """Run (or resume) the federation for `rounds` (default: the preset's comparison rounds);
    returns the final round's checkpoint (every round's is kept in `run_dir/rounds`). `seed`: the
    federation's (initial weights, the sites' draws); `schedule`: its (warmup_rounds, decay_rounds)
    (`shared.federation.file.Federation`; (0, 0): the plain schedule of `rounds`); `privacy`: its
    differential privacy (shared/federation/privacy.py; default: none); `codec`: how its sites send
    their updates (shared/federation/codec.py; default: their whole weights).
    Site k is started with `--site-index k`, so its sampling seed is fixed by the federation, not
    by the order in which the sites happen to connect."""
    bindir = Path(sys.executable).parent
    cc = setup.preset.compare
    rounds = rounds or cc.rounds
    final = run_dir / "rounds" / f"round-{rounds:04d}.safetensors"
    if final.exists() and final.with_suffix(".json").exists():
        return final
    warmup, decay = schedule
    fed = save_federation(
        Federation(
            name, setup.preset.name, rounds, len(sites), len(sites), cc.round_timeout, 0, tuple(sites),
            warmup_rounds=warmup, decay_rounds=decay, privacy=privacy, codec=codec,
        ),
        run_dir.parent / f"{run_dir.name}.toml",
    )  # fmt: skip
    port = spare_loopback_port()
    server_cmd = server_command(bindir, run_dir, fed, port, views, setup.vit_weights, seed)
    extra = ["--ycb-root", setup.ycb_root] if setup.ycb_root else []
    extra += ["--allow-preset", setup.preset.name, "--allow-views", str(views)]  # what this study asks of its sites
    with open(log_path, "ab") as log:
        server = subprocess.Popen(server_cmd, stdout=log, stderr=subprocess.STDOUT)
        clients = [
            subprocess.Popen(
                _client_command(bindir, site, k, port, data_dir, extra), stdout=log, stderr=subprocess.STDOUT
            )
            for k, site in enumerate(sites)
        ]
        try:
            code = server.wait()
        finally:
            _stop_all([server, *clients])
    if code != 0 or not final.exists():
        raise UserError(f"the {name} federation did not complete (server exit code {code}); see {log_path}")
    return final


def server_command(
    bindir: Path, run_dir: Path, fed: Path, port: int, views: int, vit_weights: Path | None, seed: int = 0
) -> list[str]:
    """`server` for this federation: a new run, or `--resume` of the one `run_dir` holds (with its
    own settings, seed included). A run directory `server` has started holds federation.json, even
    when it was stopped before its first round ended; `server --resume` then starts from fresh
    weights (server/resume.py)."""
    if (run_dir / "federation.json").is_file():
        return [str(bindir / "server"), "--port", str(port), "--resume", str(run_dir)]
    cmd = [str(bindir / "server"), "--port", str(port), "--federation", str(fed), "--run-dir", str(run_dir)]
    cmd += ["--views", str(views), "--seed", str(seed)]
    return cmd + (["--vit-weights", str(vit_weights)] if vit_weights else [])


def _client_command(bindir: Path, site: str, index: int, port: int, data_dir: Path, extra: list[str]) -> list[str]:
    return [str(bindir / "client"), "--scenario", site, "--seed", "0", "--site-index", str(index),
            "--superlink", f"127.0.0.1:{port}", "--data-dir", str(data_dir), "--port", str(spare_loopback_port()),
            *extra]  # fmt: skip


def _stop_all(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
