"""Shared fixtures: the YCB test objects beside the checkout and small rendered datasets."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_configure(config) -> None:
    """Under `make test` (pytest-xdist), each worker on its own core(s) before any test imports torch."""
    from suite_order import pin_this_worker

    pin_this_worker()


def pytest_collection_modifyitems(config, items) -> None:
    """The longest test files first, so that the workers finish together (tests/suite_order.py)."""
    from suite_order import file_seconds, longest_files_first

    order = longest_files_first([item.nodeid for item in items], file_seconds())
    items[:] = [items[i] for i in order]


@pytest.fixture(scope="session")
def ycb_root() -> Path:
    root = Path(os.environ.get("FEDGRASP_TEST_YCB_ROOT", REPO.parent / "shared" / "assets" / "ycb"))
    if not any(root.glob("Ycb*/model.urdf")):
        pytest.skip(f"YCB test objects not found at {root} (set FEDGRASP_TEST_YCB_ROOT)")
    return root


@pytest.fixture(scope="session", autouse=True)
def isolated_cache(tmp_path_factory) -> Path:
    """Keep the render cache (decimated meshes, gripper URDF) out of the user's home, and the
    tests off the network: a test that downloads serves its files on 127.0.0.1 and says so."""
    cache = tmp_path_factory.mktemp("fedgrasp-cache")
    os.environ["FEDGRASP_CACHE"] = str(cache)
    os.environ["FEDGRASP_OFFLINE"] = "1"
    os.environ["HF_HOME"] = str(cache / "huggingface")  # no weights a developer fetched change a test
    os.environ["TORCH_HOME"] = str(cache / "torch")
    for name in ("FEDGRASP_YCB_ROOT", "FEDGRASP_YCB_URL", "FEDGRASP_YCB_SHA256"):
        os.environ.pop(name, None)
    return cache


@pytest.fixture
def ycb_server(tmp_path, ycb_root, monkeypatch):
    """The YCB test objects served as the pinned tarball on 127.0.0.1: $FEDGRASP_YCB_URL and
    $FEDGRASP_YCB_SHA256 name it, and the process is online (for that server only)."""
    from ycb_archive import serve, sha256, ycb_tarball

    archive = ycb_tarball(ycb_root)
    with serve({"ycb.tar.gz": archive}, tmp_path / "served") as base:
        monkeypatch.setenv("FEDGRASP_YCB_URL", f"{base}/ycb.tar.gz")
        monkeypatch.setenv("FEDGRASP_YCB_SHA256", sha256(archive))
        monkeypatch.delenv("FEDGRASP_OFFLINE", raising=False)
        yield base


@pytest.fixture(scope="session")
def datasets(tmp_path_factory, ycb_root) -> dict[str, Path]:
    """One tiny dataset per scenario (4 scenes, 3 views), rendered with the real command."""
    from scenarios.cli import main

    out = tmp_path_factory.mktemp("datasets")
    paths = {}
    for scenario in ("prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter"):
        path = out / f"{scenario}.mcap"
        assert (
            main(
                [
                    "render",
                    "--scenario",
                    scenario,
                    "--scenes",
                    "4",
                    "--views",
                    "3",
                    "--seed",
                    "7",
                    "--ycb-root",
                    str(ycb_root),
                    "--out",
                    str(path),
                ]
            )
            == 0
        )
        paths[scenario] = path
    return paths
