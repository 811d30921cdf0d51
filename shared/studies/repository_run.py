"""A study's run directory that lives in the repository and survives any stop (`make small`).

Work on these machines stops without warning and may go on elsewhere; only what is committed
lasts. So the run directory of a long study (`docs/results/small/comparison`) is part of the
repository, and this module keeps it so:

- `write_gitignore`: the directory's `.gitignore` (what regenerates deterministically: rendered
  datasets, rendered images; checkpoints, which `CommitLoop` adds by hand).
- `prepare`, on every start of a study: relocation. A run directory cloned to another folder holds
  absolute paths in its JSON, JSON-lines and TOML files: its own, and those of other run
  directories of the same repository it reuses (a study started `--data-from` a comparison). They
  are rewritten from the repository's old folder to its new one, in one pass, before any stage
  reads them (`location.json` names the run's folder and its repository's at the last start; a
  run directory outside any repository is its own root).
- `check_data`: the datasets of the data stage are ignored by git; `data/hashes.json` holds a
  content hash of each of their scenes (`shared.dataset.reader.scene_hashes`). Datasets missing
  in a fresh clone are rendered again by the stage's own code and must hash the same, scene for
  scene; a difference stops the run with one line naming the file and the scenes.
- `CommitLoop`: runs the study's command and commits the run directory (nothing else) every
  `every_s` seconds and whenever a stage ends, with a message naming the stage and its progress.
  It never waits for a lock another git command holds: a commit that meets `.git/index.lock`
  is skipped and tried at the next turn. Checkpoints (a training run's `checkpoints/`, a
  federation's `rounds/`): a result that names one keeps exactly that one; a run folder with
  its result (`model.safetensors`) beside keeps none; a run in progress has its newest one
  committed only when it replaces one at least `checkpoint_every_s` older, and only that newest
  one stays in the tree.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes, atomic_write_json

LOCATION = "location.json"
HASHES = "data/hashes.json"
RELOCATED_SUFFIXES = (".json", ".jsonl", ".toml")
GITIGNORE = """\
# Regenerated deterministically on resume (their scenes' hashes are in data/hashes.json)
data/**/*.mcap
data/sites/
# Rendered pictures of the novel-view evaluation (the scores are in nvs/*.json)
nvs/*-renders/
# Checkpoints and federated rounds: the commit loop adds the ones a resume needs
# (shared/studies/repository_run.py)
checkpoints/
rounds/
# A federation's SuperLink state, proxy and installed app: made anew when it resumes
superlink.db*
proxy/
flwr-home/
*.pid
# The study's own console output; its last lines are committed as run-tail.log
run.log
"""
TAIL_LINES = 200
CHECKPOINT_FOLDERS = ("checkpoints", "rounds")  # training runs' and federations'


# --- on every start ---------------------------------------------------------------------------------
def write_gitignore(run_dir: Path) -> None:
    """What git keeps out of a run directory in the repository (`GITIGNORE`)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(run_dir / ".gitignore", GITIGNORE.encode())


def prepare(run_dir: Path) -> int:
    """Relocate the run directory when it was last started in another folder (a fresh clone);
    returns the number of files rewritten."""
    run_dir.mkdir(parents=True, exist_ok=True)
    here = run_dir.resolve()
    top = repository_root(here)
    location = run_dir / LOCATION
    stored = json.loads(location.read_text()) if location.is_file() else {}
    before = stored.get("repository") or earlier_root(stored.get("root"), here, top)
    rewritten = relocate(run_dir, before, str(top)) if before and before != str(top) else 0
    atomic_write_json(location, {"root": str(here), "repository": str(top)})
    return rewritten


def repository_root(folder: Path) -> Path:
    """The nearest folder at or above `folder` holding `.git` (a clone's or a worktree's); `folder`
    itself when there is none."""
    return next((p for p in (folder, *folder.parents) if (p / ".git").exists()), folder)


def earlier_root(root: str | None, here: Path, top: Path) -> str | None:
    """The repository folder of a start that recorded only the run's own folder (`root`): that
    folder less the run directory's place inside the repository."""
    if root is None:
        return None
    inside = here.relative_to(top).parts
    old = Path(root)
    if inside and old.parts[-len(inside) :] == inside:
        return str(Path(*old.parts[: -len(inside)]))
    return root if not inside else None


def relocate(run_dir: Path, old_root: str, new_root: str) -> int:
    """Rewrite the folder `old_root` to `new_root` in the run directory's JSON, JSON-lines and TOML
    files: where it stands whole (followed by a separator or a quote), never as part of a longer name."""
    pattern = re.compile(re.escape(old_root) + r'(?=[/\\"\'\s]|$)')
    count = 0
    for path in sorted(run_dir.rglob("*")):
        if not path.is_file() or path.suffix not in RELOCATED_SUFFIXES or path.name == LOCATION:
            continue
        text = path.read_text(errors="surrogateescape")
        if old_root in text:
            rewritten = pattern.sub(lambda _: new_root, text)
            if rewritten != text:
                atomic_write_bytes(path, rewritten.encode(errors="surrogateescape"))
                count += 1
    return count


# --- the data stage's datasets ------------------------------------------------------------------------
def dataset_files(manifest: dict) -> list[Path]:
    """Every dataset a comparison's data manifest names."""
    out: list[Path] = []
    for value in manifest.values():
        if isinstance(value, dict):
            out += [Path(v) for v in value.values()]
        elif isinstance(value, str):
            out.append(Path(value))
    return out


def check_data(run_dir: Path, manifest: dict, regenerate: Callable[[], object]) -> None:
    """Datasets missing are rendered again (`regenerate`) and checked against `data/hashes.json`,
    scene by scene; the first start records the hashes."""
    from shared.dataset.reader import scene_hashes

    files = dataset_files(manifest)
    stored_path = run_dir / HASHES
    missing = [f for f in files if not f.exists()]
    if missing:
        print(f"data: rendering {len(missing)} dataset(s) missing here again (they are not in git)", file=sys.stderr)
        regenerate()
    key = lambda f: os.path.relpath(f, run_dir)  # noqa: E731
    if not stored_path.is_file():
        atomic_write_json(stored_path, {key(f): scene_hashes(f) for f in files})
        return
    stored = json.loads(stored_path.read_text())
    for f in missing:
        ours, theirs = scene_hashes(f), stored.get(key(f))
        if theirs is None:
            raise UserError(f"data: {key(f)} has no recorded hashes in {HASHES}; it cannot be checked")
        if ours != theirs:
            differ = [i for i, (a, b) in enumerate(zip(ours, theirs)) if a != b]
            count = f"{len(ours)} scenes here, {len(theirs)} in the run" if len(ours) != len(theirs) else ""
            raise UserError(
                f"data: {key(f)} rendered again differs from the run's: scenes {', '.join(map(str, differ[:20]))}"
                f"{' ...' if len(differ) > 20 else ''}{count} (another renderer or PyBullet build?)"
            )


# --- commits while it runs ----------------------------------------------------------------------------
def git(repo: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=check)


def progress(run_dir: Path) -> str:
    """The stage running and how far it is, from the study's own files."""
    done = json.loads((run_dir / "timings.json").read_text()) if (run_dir / "timings.json").is_file() else {}
    running_path = run_dir / "timings-running.json"
    running = json.loads(running_path.read_text()) if running_path.is_file() else {}
    parts = [f"{len(done)} stage(s) done"]
    for name, seconds in running.items():
        if name not in done:
            parts.insert(0, f"stage '{name}' running ({seconds / 60:.0f} min)")
    journals = [p for p in run_dir.rglob("*.episodes.jsonl")]
    for j in journals:
        episodes = max(0, sum(1 for _ in j.open()) - 1)
        parts.append(f"{os.path.relpath(j, run_dir)}: {episodes} episode(s)")
    return "; ".join(parts)


@dataclass
class CommitLoop:
    """Run `command`, committing `run_dir` (inside the git work tree `repo`) as it goes."""

    repo: Path
    run_dir: Path
    label: str
    every_s: float = 900.0
    checkpoint_every_s: float = 1800.0
    poll_s: float = 20.0
    committed_at: dict[str, float] = field(default_factory=dict)  # checkpoint folder -> when its newest went in

    def run(self, command: list[str]) -> int:
        log = (self.run_dir / "run.log").open("ab")
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        last, stages = time.monotonic(), self._stages()
        try:
            while proc.poll() is None:
                time.sleep(self.poll_s)
                now_stages = self._stages()
                if now_stages != stages or time.monotonic() - last >= self.every_s:
                    ended = sorted(set(now_stages) - set(stages))
                    self.commit(f"stage(s) ended: {', '.join(ended)}" if ended else "")
                    last, stages = time.monotonic(), now_stages
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait()
        finally:
            log.close()
        self.commit(f"the study exited with {proc.returncode}")
        return int(proc.returncode)

    def _stages(self) -> list[str]:
        path = self.run_dir / "timings.json"
        return sorted(json.loads(path.read_text())) if path.is_file() else []

    def commit(self, note: str = "") -> bool:
        """One commit of the run directory; False when skipped (a lock held, nothing changed)."""
        if (self.repo / ".git" / "index.lock").exists():
            print("commit loop: another git command holds the index; trying again next turn", file=sys.stderr)
            return False
        self._write_tail()
        rel = os.path.relpath(self.run_dir, self.repo)
        try:
            staged = git(self.repo, "diff", "--cached", "--name-only").stdout.split()
            others = [f for f in staged if not f.startswith(rel + "/")]
            if others:  # a commit now would take someone else's staged changes with it
                print(
                    f"commit loop: {len(others)} file(s) outside {rel} are staged; trying again next turn",
                    file=sys.stderr,
                )
                return False
            git(self.repo, "add", "-A", "--", rel)
            self._checkpoints(rel)
            if not git(self.repo, "diff", "--cached", "--quiet", check=False).returncode:
                return False
            message = f"{self.label}: {progress(self.run_dir)}" + (f" ({note})" if note else "")
            ident = ["-c", "user.name=fedgrasp run", "-c", "user.email=run@fedgrasp.invalid"]
            if git(self.repo, "config", "user.email", check=False).stdout.strip():
                ident = []
            git(self.repo, *ident, "commit", "-q", "-m", message)
        except subprocess.CalledProcessError as e:
            print(
                f"commit loop: git failed ({(e.stderr or '').strip()[:200]}); trying again next turn", file=sys.stderr
            )
            return False
        return True

    def _write_tail(self) -> None:
        log = self.run_dir / "run.log"
        if log.is_file():
            lines = log.read_bytes().replace(b"\r", b"\n").splitlines()[-TAIL_LINES:]
            atomic_write_bytes(self.run_dir / "run-tail.log", b"\n".join(lines) + b"\n")

    def _checkpoints(self, rel: str) -> None:
        """Stage the checkpoints a resume needs and unstage the others (see the module's notes)."""
        results = "\n".join(
            p.read_text() for p in self.run_dir.rglob("*.json") if not set(p.parts) & set(CHECKPOINT_FOLDERS)
        )
        folders = sorted(p for name in CHECKPOINT_FOLDERS for p in self.run_dir.rglob(name) if p.is_dir())
        for folder in folders:
            steps = _by_step(folder)  # "step-0000250" -> its files (weights, optimizer, sidecars)
            named = [k for k, files in steps.items() if any(str(f) in results for f in files)]
            key = str(folder)
            if named:
                keep = named
            elif (folder.parent / "model.safetensors").exists():
                keep = []
            elif steps and time.monotonic() - self.committed_at.get(key, -math.inf) >= self.checkpoint_every_s:
                keep = [max(steps)]
                self.committed_at[key] = time.monotonic()
            else:  # too soon to replace the one committed
                keep = sorted({_step_of(p) for p in self._tracked(folder)})
            wanted = {str(f) for k in keep for f in steps.get(k, [])}
            for tracked in self._tracked(folder):
                if str(tracked) not in wanted:
                    git(self.repo, "rm", "-q", "--cached", "--ignore-unmatch", "--", str(tracked))
            for name in sorted(wanted):
                git(self.repo, "add", "-f", "--", name)

    def _tracked(self, folder: Path) -> list[Path]:
        return [self.repo / p for p in git(self.repo, "ls-files", "--", str(folder)).stdout.split()]


def _step_of(path: Path) -> str:
    return path.name.split(".", 1)[0]


def _by_step(folder: Path) -> dict[str, list[Path]]:
    """A checkpoint folder's files grouped by checkpoint (the name before its first dot)."""
    out: dict[str, list[Path]] = {}
    for f in sorted(folder.iterdir()):
        if f.is_file() and not f.name.endswith(".tmp"):
            out.setdefault(_step_of(f), []).append(f)
    return out
