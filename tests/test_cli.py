"""`scenarios` as a user meets it: help, one-line errors, exit codes, no partial files."""

import json
import subprocess
import sys

import pytest

SCENARIOS = [sys.executable, "-m", "scenarios.cli"]


def run(*args, **kw):
    return subprocess.run(SCENARIOS + list(args), capture_output=True, text=True, **kw)


@pytest.mark.parametrize("sub", [[], ["render"], ["info"], ["fetch-ycb"]])
def test_help(sub):
    r = run(*sub, "--help")
    assert r.returncode == 0 and "usage:" in r.stdout


@pytest.mark.parametrize(
    "args, words",
    [
        (["--scenario", "kitchen"], ["kitchen", "prism-simple", "ycb-clutter"]),
        (["--scenario", "prism-simple", "--preset", "huge"], ["huge", "tiny", "small", "paper"]),
        (["--scenario", "prism-simple", "--scenes", "0"], ["--scenes", "at least 1"]),
        (["--scenario", "prism-simple", "--views", "-2"], ["--views", "at least 1"]),
        (["--scenario", "prism-simple", "--renderer", "vulkan"], ["vulkan", "tiny", "egl"]),
        (["--scenario", "ycb-simple", "--ycb-root", "/nonexistent/ycb"], ["/nonexistent/ycb", "fetch-ycb"]),
        (["--scenario", "prism-simple", "--views", "3", "--test-views"], ["--test-views"]),
    ],
)
def test_bad_render_input_is_one_line_and_leaves_nothing(tmp_path, args, words):
    out = tmp_path / "x.mcap"
    r = run("render", *args, "--scenes" if "--scenes" not in args else "--seed", "1", "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_unwritable_output_folder(tmp_path):
    r = run("render", "--scenario", "prism-simple", "--scenes", "1", "--out", str(tmp_path / "missing" / "x.mcap"))
    assert r.returncode == 2 and "does not exist" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_missing_ycb_root_from_environment(tmp_path):
    env = {"FEDGRASP_YCB_ROOT": str(tmp_path / "empty"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    r = run("render", "--scenario", "ycb-clutter", "--scenes", "1", "--out", str(tmp_path / "x.mcap"), env=env)
    assert r.returncode == 2 and str(tmp_path / "empty") in r.stderr


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\n garbage"])
def test_info_on_bad_files(tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    for path in (bad, tmp_path / "missing.mcap"):
        r = run("info", str(path))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_render_then_info(tmp_path):
    out = tmp_path / "ps.mcap"
    r = run("render", "--scenario", "prism-simple", "--scenes", "2", "--views", "2", "--seed", "5", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # nothing from PyBullet's C code on stdout
    info = json.loads(run("info", str(out)).stdout)
    for key in (
        "scenario",
        "preset",
        "seed",
        "scenes",
        "views_per_scene",
        "width",
        "height",
        "demos",
        "objects",
        "schemas",
    ):
        assert key in info
    assert (info["scenario"], info["preset"], info["seed"], info["scenes"], info["views_per_scene"]) == (
        "prism-simple",
        "tiny",
        5,
        2,
        2,
    )
    assert (info["width"], info["height"]) == (80, 60)
    assert "foxglove.CompressedImage" in info["schemas"]
    assert [p.name for p in tmp_path.iterdir()] == ["ps.mcap"]  # no temporary file left behind
