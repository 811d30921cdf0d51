"""`server`: start Flower's SuperLink, submit the federated mVNeRF run, wait for it to finish."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from shared.cli import ArgumentParser, positive_int, run_command
from shared.errors import UserError

APP_DIR = Path(__file__).resolve().parents[1]  # the repository: pyproject.toml names the apps


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="server", description="Run a federation of mVNeRF sites on Flower's deployment engine.")
    p.add_argument("--federation", type=Path, help="federation file, e.g. deploy/federations/fed.toml")
    p.add_argument("--preset", help="override the file's preset (tiny, small, paper)")
    p.add_argument("--rounds", type=positive_int, help="override the file's number of rounds")
    p.add_argument("--run-dir", type=Path, default=Path("runs/federation"), help="checkpoints, metrics, SuperLink state")
    p.add_argument("--host", default="127.0.0.1", help="address the SuperLink listens on (default: 127.0.0.1)")
    p.add_argument("--port", type=positive_int, default=9092, help="SuperLink port for sites and control (default: 9092)")
    p.add_argument("--eval-data", nargs="*", type=Path, default=[], help="held-out --test-views datasets for NVS every eval_every rounds")
    p.add_argument("--views", type=int, choices=(1, 3), default=3, help="source views of the backbone (default: 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights (default: 0)")
    p.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its last complete round")
    return p


def detached_helpers(pid: int) -> list[int]:
    """Flower's helpers that a process started in their own sessions (`flower-superexec --parent-pid PID`)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:  # the process ended while we looked
                continue
            if b"--parent-pid" in argv and argv[argv.index(b"--parent-pid") + 1:][:1] == [str(pid).encode()]:
                found.append(int(entry.name))
    return found


def stop_group(proc: subprocess.Popen, grace: float = 20.0) -> None:
    """Stop a process we started, everything it started in its session, and its detached helpers."""
    helpers = detached_helpers(proc.pid) if Path("/proc").is_dir() else []
    for pid in helpers:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:  # already gone
            return


def wait_for_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise UserError(f"flower-superlink exited with code {proc.returncode} (see its log in the run directory)")
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host if host != "0.0.0.0" else "127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    raise UserError(f"flower-superlink did not listen on {host}:{port} within {timeout:.0f} s")


def flwr_env(run_dir: Path, host: str, port: int) -> dict[str, str]:
    home = run_dir / "flwr-home"
    home.mkdir(parents=True, exist_ok=True)
    dial = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    (home / "config.toml").write_text(f'[superlink]\ndefault = "local"\n\n[superlink.local]\naddress = "{dial}:{port}"\ninsecure = true\n')
    # Flower's processes start helpers (flower-superexec) by name: put this environment's scripts first
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    return {**os.environ, "FLWR_HOME": str(home), "PATH": path}


def list_runs(env: dict[str, str]) -> dict[str, str]:
    """Run id -> status of every run the SuperLink knows (its database outlives restarts)."""
    out = subprocess.run([str(Path(sys.executable).with_name("flwr")), "ls", "local", "--format", "json"],
                         capture_output=True, text=True, env=env)
    try:
        runs = json.loads(out.stdout).get("runs", [])
    except json.JSONDecodeError:
        return {}
    return {str(r.get("run-id", r.get("run_id"))): str(r.get("status")) for r in runs}


def last_round(run_dir: Path) -> tuple[int, Path | None]:
    sidecars = sorted((run_dir / "rounds").glob("round-*.json"))
    if not sidecars:
        return 0, None
    return int(json.loads(sidecars[-1].read_text())["round"]), sidecars[-1].with_suffix(".safetensors")


def serve(args) -> int:
    from server.federation import load_federation

    if args.resume is not None:
        run_dir = args.resume
        saved = run_dir / "federation.json"
        if not saved.is_file():
            raise UserError(f"--resume: {run_dir} holds no federated run (no federation.json)")
        settings = json.loads(saved.read_text())
        offset, checkpoint = last_round(run_dir)
    else:
        if args.federation is None:
            raise UserError("give --federation FILE (or --resume DIR)")
        fed = load_federation(args.federation, preset=args.preset, rounds=args.rounds)
        run_dir = args.run_dir
        if (run_dir / "federation.json").exists():
            raise UserError(f"{run_dir} already holds a federated run; use --resume {run_dir} or a new --run-dir")
        run_dir.mkdir(parents=True, exist_ok=True)
        settings = {"name": fed.name, "preset": fed.preset, "rounds": fed.rounds, "clients": fed.clients,
                    "min-clients": fed.min_clients, "round-timeout": float(fed.round_timeout), "eval-every": fed.eval_every,
                    "eval-data": ",".join(str(p.resolve()) for p in args.eval_data), "views": args.views, "seed": args.seed}
        (run_dir / "federation.json").write_text(json.dumps(settings, indent=2))
        offset, checkpoint = 0, None
    if offset >= settings["rounds"]:
        print(f"server: {run_dir} already finished {offset} rounds", file=sys.stderr)
        return 0
    run_config = {k: v for k, v in settings.items() if k != "name"}
    run_config.update({"run-dir": str(run_dir.resolve()), "round-offset": offset,
                       "resume-from": str(checkpoint.resolve()) if checkpoint else ""})
    env = flwr_env(run_dir, args.host, args.port)
    bindir = Path(sys.executable).parent
    superlink = subprocess.Popen(
        [str(bindir / "flower-superlink"), "--insecure", "--database", str(run_dir / "superlink.db"),
         "--disable-runtime-dependency-installation", "--host", args.host, "--port", str(args.port)],
        stdout=open(run_dir / "superlink.log", "ab"), stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        wait_for_port(args.host, args.port, 60, superlink)
        overrides = " ".join(f"{k}={json.dumps(v)}" for k, v in run_config.items())
        before = set(list_runs(env))
        submitted = subprocess.run([str(bindir / "flwr"), "run", str(APP_DIR), "local", "--stream", "--run-config", overrides],
                                   env=env)
        ours = lambda: [st for rid, st in list_runs(env).items() if rid not in before]  # noqa: E731
        status, deadline = None, time.monotonic() + 60
        while time.monotonic() < deadline:
            found = ours()
            status = found[0] if found else None
            if status is not None and status.startswith("finished"):
                break
            time.sleep(1)
        if status != "finished:completed":
            print(f"server: the run ended as {status!r} (flwr run exited {submitted.returncode})", file=sys.stderr)
            return 1
        print(f"server: {settings['rounds']} rounds completed; checkpoints in {run_dir / 'rounds'}", file=sys.stderr)
        return 0
    finally:
        stop_group(superlink)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so the cleanup in `finally` runs
    return run_command("server", lambda: serve(args))


if __name__ == "__main__":
    sys.exit(main())
