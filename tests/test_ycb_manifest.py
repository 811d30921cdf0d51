"""The pinned YCB set: its manifest, the check of what a download installs, and fetching on demand."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from ycb_archive import serve, ycb_tarball

from scenarios.cli import main as scenarios_main
from scenarios.fetch import FetchError, fetch_ycb
from scenarios.manifest import build_manifest, git_blob_id, load_manifest, verify_objects
from scenarios.ycb import resolve_ycb_root
from shared.base.errors import UserError

MANIFEST = load_manifest()


def test_git_blob_id_is_gits():
    assert (
        git_blob_id(b"hello\n") == "ce013625030ba8dba906f756967f9e9ca394464a"
    )  # `echo hello | git hash-object --stdin`
    assert git_blob_id(b"") == "e69de29bb2d1d6434b8b29ae775ad8c2e48c5391"


def test_manifest_pins_one_commit_of_sixteen_objects():
    assert MANIFEST.commit == "57cc4007607f6bcbb0a5364ccab7636faf7a91e4" and len(MANIFEST.objects) == 16
    assert all(f"{name}/model.urdf" in MANIFEST.files for name in MANIFEST.objects)
    assert all(len(e["git_blob"]) == 40 for e in MANIFEST.files.values())


def test_the_test_objects_are_the_pinned_files(ycb_root):
    """Every file of the (incomplete) test copy is byte for byte the pinned commit's; what it lacks is reported."""
    objects = {p.parent.name: p.parent for p in ycb_root.glob("Ycb*/model.urdf")}
    missing = verify_objects(objects, MANIFEST)
    present = {f"{n}/{f.name}" for n, d in objects.items() for f in d.iterdir()}
    assert set(missing) == {f for f in MANIFEST.files if f.split("/")[0] in objects} - present
    assert "YcbHammer/textured_reoriented.obj" in missing  # SOURCE.md: no visual mesh


@pytest.mark.parametrize(
    "edit, words",
    [
        ({"YcbFoamBrick/model.urdf": b"<robot name='evil'/>"}, "differs from the pinned"),
        ({"YcbFoamBrick/extra.py": b"print('hi')"}, "not a file of the pinned"),
    ],
)
def test_a_changed_or_foreign_file_installs_nothing(tmp_path, ycb_root, edit, words):
    archive = ycb_tarball(ycb_root, ("YcbFoamBrick", "YcbHammer"), edit)
    with serve({"a.tar.gz": archive}, tmp_path / "srv") as base, pytest.raises(FetchError, match=words):
        fetch_ycb(tmp_path / "ycb", f"{base}/a.tar.gz", progress=False)
    assert not (tmp_path / "ycb").exists() and list(tmp_path.iterdir()) == [tmp_path / "srv"]


def test_without_a_manifest_ones_own_set_installs(tmp_path, ycb_root):
    archive = ycb_tarball(ycb_root, ("YcbFoamBrick",), {"YcbFoamBrick/model.urdf": b"<robot name='mine'/>"})
    with serve({"a.tar.gz": archive}, tmp_path / "srv") as base:
        assert fetch_ycb(tmp_path / "ycb", f"{base}/a.tar.gz", progress=False, manifest=None).names == ["YcbFoamBrick"]


def test_build_manifest_from_a_git_repository(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git not installed")
    repo = tmp_path / "repo"
    (repo / "pybullet_object_models/ycb_objects/YcbThing").mkdir(parents=True)
    (repo / "pybullet_object_models/ycb_objects/YcbThing/model.urdf").write_bytes(b"<robot/>\n")
    (repo / "README.md").write_text("not an object\n")
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "objects"], check=True)
    m = build_manifest(repo / ".git", "HEAD", "me/objects")
    entry = m["files"]["YcbThing/model.urdf"]
    assert list(m["files"]) == ["YcbThing/model.urdf"] and entry["size"] == 9
    assert entry["git_blob"] == git_blob_id(b"<robot/>\n") and len(m["commit"]) == 40


def test_missing_objects_are_fetched_on_demand(tmp_path, ycb_server, capsys):
    root = resolve_ycb_root(tmp_path / "cache" / "ycb")
    assert len(list(root.glob("Ycb*/model.urdf"))) == 16
    err = capsys.readouterr().err
    assert "fetching them from http://127.0.0.1" in err and "16 YCB objects installed" in err and "textures" in err
    assert resolve_ycb_root(root) == root  # present now: nothing fetched
    assert "fetching" not in capsys.readouterr().err


def test_offline_says_what_to_fetch_and_where(tmp_path, ycb_server, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(UserError, match=r"offline.*download http://127\.0\.0\.1.*ycb\.tar\.gz.*into") as err:
        resolve_ycb_root(tmp_path / "ycb")
    assert str(tmp_path / "ycb") in str(err.value) and not (tmp_path / "ycb").exists()


def test_failed_download_is_one_line_with_the_way_out(tmp_path, ycb_server, monkeypatch):
    monkeypatch.setenv("FEDGRASP_YCB_URL", f"{ycb_server}/nothing-here.tar.gz")
    with pytest.raises(UserError, match="download failed.*HTTP 404.*unpack its Ycb") as err:
        resolve_ycb_root(tmp_path / "ycb")
    assert "\n" not in str(err.value)


def test_fetch_command_offline_and_online(tmp_path, ycb_server, capsys, monkeypatch):
    assert scenarios_main(["fetch-ycb", "--offline", "--root", str(tmp_path / "a")]) == 2
    assert "offline: not downloading" in capsys.readouterr().err and not (tmp_path / "a").exists()
    monkeypatch.delenv("FEDGRASP_OFFLINE")  # --offline set it for this process; the fixture restores it
    monkeypatch.delenv("HF_HUB_OFFLINE")
    assert scenarios_main(["fetch-ycb", "--root", str(tmp_path / "b")]) == 0
    assert "16 objects installed, 16 present" in capsys.readouterr().err
