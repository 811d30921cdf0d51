"""A run directory kept in the repository: relocation, regenerated data checked scene by scene, and the
commit loop (only the run directory, never waiting on a lock, the checkpoints a resume needs)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import torch

from shared.base.errors import UserError
from shared.config.presets import get_preset
from shared.dataset.reader import scene_hashes
from shared.studies.repository_run import HASHES, CommitLoop, check_data, git, prepare, write_gitignore


def _repo(path: Path) -> Path:
    path.mkdir(parents=True)
    for args in (["init", "-q", "-b", "main"], ["config", "user.email", "t@t.invalid"], ["config", "user.name", "t"]):
        git(path, *args)
    (path / "code.py").write_text("x = 1\n")
    git(path, "add", "code.py")
    git(path, "commit", "-q", "-m", "code")
    return path


def test_a_run_directory_moved_elsewhere_is_relocated(tmp_path):
    old = tmp_path / "a" / "run"
    old.mkdir(parents=True)
    prepare(old)
    (old / "backbones").mkdir()
    (old / "backbones" / "pool.json").write_text(json.dumps({"checkpoint": str(old / "runs" / "x.safetensors")}))
    (old / "runs.toml").write_text(f'data = "{old}/data/sites/a.mcap"\n')
    (old / "notes.txt").write_text(str(old))  # not a file a stage reads: left alone
    new = tmp_path / "b" / "run"
    shutil.copytree(old, new)
    assert prepare(new) == 2
    assert json.loads((new / "backbones" / "pool.json").read_text())["checkpoint"] == str(
        new / "runs" / "x.safetensors"
    )
    assert (new / "runs.toml").read_text() == f'data = "{new}/data/sites/a.mcap"\n'
    assert (new / "notes.txt").read_text() == str(old)
    assert prepare(new) == 0  # once relocated, nothing more to do
    assert prepare(old) == 0  # the original stays as it was


def test_paths_into_another_run_of_the_repository_are_relocated_with_it(tmp_path):
    """A study started `--data-from` a comparison names the comparison's files: a clone elsewhere
    must rewrite those too, and a start recorded before the repository's folder was (only `root`)
    still relocates."""
    old = tmp_path / "main"
    (old / ".git").mkdir(parents=True)
    study, comparison = old / "docs" / "study", old / "docs" / "comparison"
    prepare(study)
    data = {"grasp": f"{comparison}/data/grasp.mcap", "other": f"{tmp_path}/main2/x.mcap", "top": str(old)}
    (study / "manifest.json").write_text(json.dumps(data))
    new = tmp_path / "clone" / "main"
    shutil.copytree(old, new)
    assert prepare(new / "docs" / "study") == 1
    got = json.loads((new / "docs" / "study" / "manifest.json").read_text())
    assert got == {
        "grasp": f"{new}/docs/comparison/data/grasp.mcap",
        "other": f"{tmp_path}/main2/x.mcap",
        "top": str(new),
    }
    assert json.loads((new / "docs" / "study" / "location.json").read_text())["repository"] == str(new)

    legacy = tmp_path / "legacy" / "main"
    shutil.copytree(old, legacy)
    (legacy / "docs" / "study" / "location.json").write_text(json.dumps({"root": str(study)}))
    assert prepare(legacy / "docs" / "study") == 1
    got = json.loads((legacy / "docs" / "study" / "manifest.json").read_text())
    assert got["grasp"] == f"{legacy}/docs/comparison/data/grasp.mcap"


def _render(path: Path, seed: int) -> None:
    from scenarios.dataset import RenderJob, render_dataset

    render_dataset(RenderJob("prism-simple", path, get_preset("tiny"), seed=seed, scenes=2, demos=False))


@pytest.mark.slow
def test_regenerated_data_is_checked_scene_by_scene(tmp_path):
    run = tmp_path / "run"
    data = run / "data" / "test-prism-simple.mcap"
    data.parent.mkdir(parents=True)
    _render(data, 5)
    manifest = {"test": {"prism-simple": str(data)}}
    check_data(run, manifest, lambda: pytest.fail("nothing is missing"))  # the first start records the hashes
    recorded = json.loads((run / HASHES).read_text())
    assert (
        recorded == {"data/test-prism-simple.mcap": scene_hashes(data)}
        and len(recorded[str(data.relative_to(run))]) == 2
    )
    data.unlink()
    check_data(run, manifest, lambda: _render(data, 5))  # rendered again: the same scenes
    data.unlink()
    with pytest.raises(
        UserError, match=r"data/test-prism-simple.mcap rendered again differs from the run's: scenes 0, 1"
    ):
        check_data(run, manifest, lambda: _render(data, 6))


def test_scene_hashes_tell_scenes_apart(datasets):
    hashes = scene_hashes(datasets["prism-simple"])
    assert len(hashes) == len(set(hashes)) >= 2  # each scene its own
    assert scene_hashes(datasets["prism-simple"]) == hashes  # and the same on every read


def test_the_loop_commits_only_the_run_directory_and_skips_a_held_lock(tmp_path):
    repo = _repo(tmp_path / "repo")
    run = repo / "docs" / "results" / "r"
    write_gitignore(run)
    (run / "data").mkdir()
    (run / "data" / "big.mcap").write_bytes(b"x" * 100)  # regenerated: ignored
    (run / "timings.json").write_text(json.dumps({"data": 1.0}))
    (run / "timings-running.json").write_text(json.dumps({"pool: backbone": 125.0}))
    (repo / "code.py").write_text("x = 2\n")  # the developer's edit: never the loop's to commit
    loop = CommitLoop(repo, run, "small comparison")
    (repo / ".git" / "index.lock").write_text("")
    assert not loop.commit()  # another git command holds the index: skipped at once, not waited for
    (repo / ".git" / "index.lock").unlink()
    git(repo, "add", "code.py")
    assert not loop.commit()  # staged changes outside the run directory: a commit would take them along
    git(repo, "reset", "-q", "code.py")
    assert loop.commit()
    files = git(repo, "show", "--name-only", "--format=%s", "HEAD").stdout.split("\n")
    assert files[0] == "small comparison: stage 'pool: backbone' running (2 min); 1 stage(s) done"
    assert set(filter(None, files[1:])) == {
        f"docs/results/r/{n}" for n in (".gitignore", "timings.json", "timings-running.json")
    }
    assert git(repo, "status", "--porcelain", "code.py").stdout.startswith(
        " M"
    )  # the edit is still only the developer's
    assert not loop.commit()  # nothing changed: no empty commit


def _checkpoint(folder: Path, step: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step-{step:07d}.safetensors"
    path.write_bytes(b"w" * 10)
    path.with_suffix(".json").write_text("{}")
    return path


def _tracked(repo: Path, folder: str) -> list[str]:
    return sorted(Path(p).name for p in git(repo, "ls-files", "--", folder).stdout.split())


def test_checkpoints_kept_are_the_ones_a_resume_needs(tmp_path):
    repo = _repo(tmp_path / "repo")
    run = repo / "run"
    write_gitignore(run)
    pool = run / "runs" / "pool" / "checkpoints"
    readout = run / "grasp" / "pool" / "checkpoints"
    loop = CommitLoop(repo, run, "r", checkpoint_every_s=3600)
    _checkpoint(pool, 100)
    _checkpoint(readout, 20)
    assert loop.commit()
    assert _tracked(repo, "run/runs/pool/checkpoints") == ["step-0000100.json", "step-0000100.safetensors"]
    _checkpoint(pool, 200)  # newer, but the committed one is not 30 minutes old: it waits
    loop.commit()
    assert _tracked(repo, "run/runs/pool/checkpoints") == ["step-0000100.json", "step-0000100.safetensors"]
    loop.committed_at = {k: time.monotonic() - 3601 for k in loop.committed_at}
    (run / "timings.json").write_text("{}")
    assert loop.commit()
    assert _tracked(repo, "run/runs/pool/checkpoints") == ["step-0000200.json", "step-0000200.safetensors"]
    # the readout finished: its model is the result, its checkpoints go
    (run / "grasp" / "pool" / "model.safetensors").write_bytes(b"m")
    # the backbone finished: the result names its checkpoint, which stays (and only it)
    final = _checkpoint(pool, 300)
    (run / "backbones").mkdir()
    (run / "backbones" / "pool.json").write_text(json.dumps({"checkpoint": str(final)}))
    assert loop.commit()
    assert _tracked(repo, "run/runs/pool/checkpoints") == ["step-0000300.json", "step-0000300.safetensors"]
    assert _tracked(repo, "run/grasp/pool/checkpoints") == []
    assert "model.safetensors" in _tracked(repo, "run/grasp/pool")


# --- the whole thing: a comparison stopped twice and resumed from fresh clones ----------------------------
def _compare(repo: Path, ycb_root: Path, stop_when=None) -> int:
    """`fedgrasp compare` (tiny, pool only) in `repo`'s run directory; killed (SIGKILL, its whole process
    group, as a stopped session) once `stop_when(run_dir)` holds."""
    import os
    import signal
    import subprocess
    import sys

    run = repo / "docs" / "results" / "tiny"
    argv = [sys.executable, "-m", "shared.commands", "compare", "--preset", "tiny", "--only", "pool", "--brief"]
    argv += ["--run-dir", str(run), "--resume", "--ycb-root", str(ycb_root), "--workers", "2"]
    proc = subprocess.Popen(argv, cwd=Path(__file__).resolve().parents[1], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    while proc.poll() is None:
        if stop_when is not None and stop_when(run):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return -9
        time.sleep(0.05)
    return proc.returncode


def _commit_and_clone(repo: Path, to: Path) -> Path:
    run = repo / "docs" / "results" / "tiny"
    write_gitignore(run)
    assert CommitLoop(repo, run, "tiny", checkpoint_every_s=0).commit()
    git(to.parent, "clone", "-q", str(repo), str(to))
    return to


def _mid_readout_training(run: Path) -> bool:
    ckpt = run / "grasp" / "pool" / "checkpoints"
    return any(ckpt.glob("step-*[0-9].json")) and not (run / "grasp" / "pool" / "model.safetensors").exists()


def _mid_evaluation(run: Path) -> bool:
    journal = run / "grasp" / "pool-eval.json.episodes.jsonl"
    return (
        journal.is_file()
        and len(journal.read_text().splitlines()) >= 3
        and not (run / "grasp" / "pool-eval.json").exists()
    )


@pytest.mark.slow
def test_long_run_starts_its_study_from_the_installed_code_not_the_working_folders(tmp_path):
    """`fedgrasp long-run` runs its command as `python -P -m shared.commands`: a `shared/` package in the folder it
    is started from (a user's copy, another checkout) is not imported in place of the installed one."""
    import subprocess
    import sys

    git(tmp_path, "init", "-q")
    git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "init")
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "__init__.py").write_text("raise SystemExit('the decoy shared package was imported')\n")
    fedgrasp = Path(sys.executable).with_name("fedgrasp")
    # docs/ does not exist either: the run directory's nearest existing folder names the work tree
    argv = [str(fedgrasp), "long-run", "--run-dir", "docs/r", "--every", "60", "--", "weights", "--list"]
    done = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "decoy" not in done.stderr, done.stderr[-2000:]
    plain = subprocess.run([sys.executable, "-m", "shared.commands", "weights", "--list"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert "decoy" in plain.stderr  # without -P the same child imports it: the check above can fail
    outside = tmp_path.parent / f"{tmp_path.name}-not-git" / "a" / "b"
    outside.parents[1].mkdir()
    done = subprocess.run([*argv[:2], "--run-dir", str(outside), "--", "weights"], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.strip().endswith("is not inside a git work tree"), done.stderr


@pytest.mark.slow
def test_a_comparison_stopped_twice_resumes_from_fresh_clones_to_the_uninterrupted_result(tmp_path, ycb_root):
    import gzip

    from safetensors.torch import load_file

    whole = _repo(tmp_path / "whole")
    assert _compare(whole, ycb_root) == 0
    first = _repo(tmp_path / "first")
    assert _compare(first, ycb_root, _mid_readout_training) == -9
    second = _commit_and_clone(first, tmp_path / "second")  # only what git tracks goes on
    assert not list((second / "docs/results/tiny/data").glob("*.mcap"))  # the datasets are not in git
    assert list((second / "docs/results/tiny/grasp/pool/checkpoints").glob("step-*.safetensors"))
    assert _compare(second, ycb_root, _mid_evaluation) == -9
    third = _commit_and_clone(second, tmp_path / "third")
    assert (third / "docs/results/tiny/grasp/pool-eval.json.episodes.jsonl").is_file()
    assert _compare(third, ycb_root) == 0
    a, b = whole / "docs/results/tiny", third / "docs/results/tiny"
    for name in ("pool-eval.episodes.jsonl.gz", "random-eval.episodes.jsonl.gz", "base-eval.episodes.jsonl.gz"):
        assert gzip.decompress((a / "grasp" / name).read_bytes()) == gzip.decompress((b / "grasp" / name).read_bytes())
    for model in ("runs/pool/model.safetensors", "grasp/pool/model.safetensors", "grasp/base/model.safetensors"):
        wa, wb = load_file(a / model), load_file(b / model)
        assert wa.keys() == wb.keys() and all(torch.allclose(wa[k], wb[k], rtol=0, atol=1e-6) for k in wa)
    commits = json.loads((b / "commits.json").read_text())
    assert len(commits["pool: grasp training"]["started"]) == 2  # begun, stopped, resumed: two segments
    assert json.loads((b / "location.json").read_text())["root"] == str(b.resolve())
