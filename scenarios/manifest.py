"""The YCB object set pinned to one commit, and the check that installed files are its files.

`ycb-manifest.json` (beside this module) names the repository, the commit and, for every file of
its `Ycb*` object folders, the git blob id (SHA-1 over "blob <size>\\0" + bytes, the id the
commit itself records), plus the size and a SHA-256 where the bytes were at hand when the manifest
was made (the clone it was made from lacked the 16 largest blobs, the textures: those are pinned by
their blob id alone). A download's own bytes need not be stable (GitHub may recompress an archive), its files are;
so `fetch_ycb` checks each unpacked file against the manifest before anything is installed.

A file the manifest does not list, or whose bytes differ, is an error: the archive is not the
pinned object set. Files the manifest lists but the archive lacks are allowed and reported: real
downloads are often incomplete (textures, visual meshes), and the loader falls back for those
(`scenarios.ycb`). `python -m scenarios.manifest GIT_DIR COMMIT` rebuilds the manifest from a
clone of the repository.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

MANIFEST_PATH = Path(__file__).with_name("ycb-manifest.json")
OBJECTS_PREFIX = "pybullet_object_models/ycb_objects"


class ManifestError(Exception):
    """Unpacked files that are not the pinned object set's (one-line message)."""


@dataclass(frozen=True)
class Manifest:
    repository: str
    commit: str
    files: dict[str, dict]  # "YcbBanana/model.urdf" -> {"size", "git_blob", "sha256"} (size, sha256 may be None)

    @property
    def archive_url(self) -> str:
        return f"https://github.com/{self.repository}/archive/{self.commit}.tar.gz"

    @property
    def objects(self) -> list[str]:
        return sorted({name.split("/")[0] for name in self.files})


def load_manifest(path: Path = MANIFEST_PATH) -> Manifest:
    data = json.loads(Path(path).read_text())
    return Manifest(data["repository"], data["commit"], data["files"])


def git_blob_id(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data, usedforsecurity=False).hexdigest()


def verify_objects(objects: dict[str, Path], manifest: Manifest) -> list[str]:
    """Check every file in the object folders against the manifest; return the listed files missing
    from them (of the objects present). Raises ManifestError on a file that is unknown or differs."""
    missing = []
    for name, folder in sorted(objects.items()):
        present = {p.relative_to(folder).as_posix(): p for p in folder.rglob("*") if p.is_file()}
        for rel, path in sorted(present.items()):
            _check_file(f"{name}/{rel}", path.read_bytes(), manifest)
        listed = [f for f in manifest.files if f.startswith(f"{name}/")]
        missing += [f for f in listed if f.split("/", 1)[1] not in present]
    return sorted(missing)


def _check_file(key: str, data: bytes, manifest: Manifest) -> None:
    entry = manifest.files.get(key)
    pinned = f"{manifest.repository}@{manifest.commit[:12]}"
    if entry is None:
        raise ManifestError(f"{key} is not a file of the pinned YCB set ({pinned})")
    if entry.get("size") not in (None, len(data)) or git_blob_id(data) != entry["git_blob"]:
        raise ManifestError(f"{key} differs from the pinned YCB set ({pinned}): corrupt or another version")
    if entry.get("sha256") and hashlib.sha256(data).hexdigest() != entry["sha256"]:
        raise ManifestError(f"{key}: sha256 differs from the pinned YCB set ({pinned})")


def build_manifest(git_dir: Path, commit: str, repository: str) -> dict:
    """The manifest of `commit` in the repository at git_dir (a bare or ordinary clone)."""

    def git(*args: str) -> bytes:
        return subprocess.run(["git", f"--git-dir={git_dir}", *args], check=True, capture_output=True).stdout

    commit = git("rev-parse", f"{commit}^{{commit}}").decode().strip()
    files: dict[str, dict] = {}
    for line in git("ls-tree", "-r", "-l", commit, f"{OBJECTS_PREFIX}/").decode().splitlines():
        meta, path = line.split("\t", 1)
        _, kind, blob, size = meta.split()
        rel = path.removeprefix(f"{OBJECTS_PREFIX}/")
        if kind != "blob" or not rel.startswith("Ycb"):
            continue
        try:  # a partial clone may lack the largest blobs: their git id still pins them
            sha256: str | None = hashlib.sha256(git("cat-file", "blob", blob)).hexdigest()
        except subprocess.CalledProcessError:
            sha256 = None
        files[rel] = {"size": int(size) if size.isdigit() else None, "git_blob": blob, "sha256": sha256}
    return {"repository": repository, "commit": commit, "prefix": OBJECTS_PREFIX, "files": files}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write the YCB manifest of one commit (from a git clone).")
    parser.add_argument("git_dir", type=Path, help="the clone's .git directory")
    parser.add_argument("commit", help="commit (or branch) to pin")
    parser.add_argument("--repository", default="eleramp/pybullet-object-models", help="owner/name on GitHub")
    parser.add_argument("--out", type=Path, default=MANIFEST_PATH, help="where to write it")
    args = parser.parse_args(argv)
    try:
        manifest = build_manifest(args.git_dir, args.commit, args.repository)
    except (subprocess.CalledProcessError, FileNotFoundError) as e:
        print(f"manifest: cannot read {args.commit} from {args.git_dir}: {e}", file=sys.stderr)
        return 1
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    tmp.replace(args.out)
    print(f"{args.out}: {len(manifest['files'])} files of {manifest['commit'][:12]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
