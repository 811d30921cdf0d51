"""Benchmark: images per second of `scenarios render` against bare PyBullet `getCameraImage` calls.

Run with `make bench` (pytest -s, so the table is printed). It measures and reports; it asserts only
that every measurement ran and every dataset it wrote is complete, never a timing threshold.

Part 1 (per image): prism-clutter scenes are built once each; on the same world, in the same process,
bare `Renderer.raw` calls (one `getCameraImage` per view) and our per-view pipeline
(`Renderer.render` + `encode_scene`, i.e. array conversion, id lookup and PNG encoding) are timed,
alternating which goes first, best of several repeats. The MCAP write of the encoded scene is timed
as well, in its own column. Goal of the issue: ours / bare >= 0.9.

Part 2 (whole command): `scenarios render` as a user runs it (a fresh interpreter per run) for
prism-simple and ycb-simple, scenes/s and images/s end to end, including interpreter start-up,
physics settling and (where on) grasp demonstrations. Bare `getCameraImage` on the very same scenes
and views (rebuilt here from the same seeds) is timed alongside.

An "image" is one camera view: a getCameraImage call gives RGB, depth and segmentation at once, and
our pipeline stores RGB, depth and ids for it.

Output: stdout, and `$FEDGRASP_BENCH_OUT/render.md` (default: `bench-results/render.md` in the repo).
"""

from __future__ import annotations

import contextlib
import os
import pkgutil
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import benchkit
import pytest
from benchkit import REPO

from scenarios.bullet import BulletClient, pybullet
from scenarios.cameras import random_views
from scenarios.cli import dataset_summary
from scenarios.renderer import Renderer, sample_light
from scenarios.scenario import build_scene, get_scenario
from scenarios.scene import prepare_ycb, scene_rng
from scenarios.world import World
from scenarios.ycb import YcbLibrary
from shared.base.errors import UserError
from shared.config.presets import get_preset
from shared.dataset import format as fmt
from shared.dataset.scene import CameraView, SceneData
from shared.dataset.writer import DatasetWriter, encode_scene
from shared.geometry.camera import CameraIntrinsics

YCB_ROOT = Path(
    os.environ.get("FEDGRASP_TEST_YCB_ROOT") or Path(__file__).resolve().parents[3] / "shared" / "assets" / "ycb"
)
SEED = 0
GOAL = 0.9

# Part 1: (scenes, views per scene, repeats) per resolution; a smoke run (benchkit.SMOKE) renders one scene's
# two views once, at tiny's image size only.
PER_IMAGE_PLAN = {(80, 60): (1, 2, 1)} if benchkit.SMOKE else {(80, 60): (6, 12, 5), (640, 480): (3, 6, 3)}
# Part 2: runs of each command (the best is reported), and of the bare calls and the start-up probe.
COMMAND_REPEATS = 1 if benchkit.SMOKE else 2
BARE_REPEATS, STARTUP_REPEATS = (1, 1) if benchkit.SMOKE else (2, 3)


log = benchkit.logger("bench_render")


@contextlib.contextmanager
def captured_output():
    """Collect C-level writes to stdout and stderr (the EGL plugin's chatter) instead of showing them."""
    sys.stdout.flush()
    sys.stderr.flush()
    box = {"text": ""}
    with tempfile.TemporaryFile() as sink:
        saved = (os.dup(1), os.dup(2))
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield box
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            box["text"] = sink.read().decode(errors="replace")


def quiet_if(kind: str):
    return captured_output() if kind == "egl" else contextlib.nullcontext()


# --- fixtures -----------------------------------------------------------------------------------
NOTES = [
    "## Notes",
    "",
    "- An image is one camera view (RGB + depth + ids from one getCameraImage call).",
    "- Timings are wall clock on a shared machine: expect a few per cent of noise between runs.",
    "- Per-image conversion = best `Renderer.render` - best bare call, so noise can make it slightly negative.",
]
report = benchkit.report_fixture(
    "render.md",
    "# Rendering throughput (`tests/bench/bench_render.py`)",
    ("machine", "per_image", "command", "notes"),
    initial={"notes": NOTES},
)


@pytest.fixture(scope="module")
def egl() -> tuple[bool, str]:
    """(loads, GL renderer or the reason it does not load)."""
    try:
        with captured_output():
            World(renderer="egl").close()
    except UserError as e:
        return False, str(e)
    except Exception as e:  # noqa: BLE001 - any failure of the plugin means: not available here
        return False, f"{type(e).__name__}: {e}"
    # Which GL implementation it got (World silences the plugin's banner, so ask the plugin directly).
    loader = pkgutil.get_loader("eglRenderer")
    with captured_output() as out:
        client = BulletClient(connection_mode=pybullet.DIRECT)
        client.loadPlugin(loader.get_filename(), "_eglRendererPlugin")
        client.disconnect()
    lines = out["text"].splitlines()
    gl = next((line.split("=", 1)[1] for line in lines if line.startswith("GL_RENDERER=")), "not reported")
    return True, gl


@pytest.fixture(scope="module")
def machine(report, egl):
    cpu, usable, load = benchkit.cpu_model(), benchkit.usable_cores(), benchkit.load_average()
    import cv2
    import numpy as np

    report["machine"] = [
        "## Machine",
        "",
        f"- CPU: {cpu}; cores: {os.cpu_count()} ({usable} usable by this process)",
        f"- load average at start (1/5/15 min): {load}",
        f"- Python {platform.python_version()}, pybullet {metadata.version('pybullet')} "
        f"(numpy buffers: {'yes' if pybullet.isNumpyEnabled() else 'no'}), numpy {np.__version__}, OpenCV {cv2.__version__}",
        f"- EGL: {'loads, GL renderer ' + egl[1] if egl[0] else 'not available (' + egl[1] + ')'}",
        "",
    ]
    return report


@pytest.fixture(scope="module")
def ycb(machine) -> tuple[Path | None, str]:
    """(YCB root, note): the render cache is built here once, so no timed run pays for it."""
    if not any(YCB_ROOT.glob("Ycb*/model.urdf")):
        return None, f"no YCB objects at {YCB_ROOT}"
    t = time.perf_counter()
    library = prepare_ycb(YCB_ROOT)
    return (
        YCB_ROOT,
        f"{len(library.names)} objects from {YCB_ROOT}; render cache built in {time.perf_counter() - t:.1f} s (not timed below)",
    )


# --- part 1: per image --------------------------------------------------------------------------
@dataclass
class PerImage:
    images: int
    bare: float  # seconds, summed over scenes (best repeat of each)
    render: float  # Renderer.render (raw + conversion)
    encode: float  # encode_scene of the rendered views
    ours: float  # best repeat of render + encode
    ours_write: float  # best repeat of render + encode + MCAP write
    write: float
    build: float  # scene construction (settling included), once per scene


def measure_per_image(kind: str, width: int, height: int, scenes: int, views: int, repeats: int, out: Path) -> PerImage:
    spec = get_scenario("prism-clutter")
    intrinsics = CameraIntrinsics.d415(width, height)
    sums = dict(bare=0.0, render=0.0, encode=0.0, ours=0.0, ours_write=0.0, write=0.0, build=0.0)
    with DatasetWriter(out, {"benchmark": "bench_render per image", "renderer": kind}) as writer:
        for k in range(scenes):
            rng = scene_rng(SEED, spec.name, k)
            world = World(renderer=kind)
            try:
                t = time.perf_counter()
                objects = build_scene(world, spec, rng, None)
                sums["build"] += time.perf_counter() - t
                light = sample_light(rng)
                poses = [v.pose() for v in random_views(rng, views)]
                record = {"scenario": spec.name, "scene_index": k, "seed": SEED, "objects": objects, "renderer": kind}
                renderer = Renderer(world)
                renderer.raw(intrinsics, poses[0], light)  # warm-up (EGL: creates the GL context and buffers)
                runs: dict[str, list[float]] = {
                    name: [] for name in ("bare", "render", "encode", "write", "ours", "ours_write")
                }
                for rep in range(repeats):
                    for mode in ("bare", "ours") if rep % 2 == 0 else ("ours", "bare"):
                        if mode == "bare":
                            t = time.perf_counter()
                            for pose in poses:
                                renderer.raw(intrinsics, pose, light)
                            runs["bare"].append(time.perf_counter() - t)
                            continue
                        t0 = time.perf_counter()
                        cams = [
                            CameraView(intrinsics, pose, *renderer.render(intrinsics, pose, light)) for pose in poses
                        ]
                        t1 = time.perf_counter()
                        messages = encode_scene(SceneData(k, record, cams))
                        t2 = time.perf_counter()
                        writer.write(messages, record)
                        t3 = time.perf_counter()
                        assert len(cams) == views and len(messages) == 1 + 5 * views
                        runs["render"].append(t1 - t0)
                        runs["encode"].append(t2 - t1)
                        runs["write"].append(t3 - t2)
                        runs["ours"].append(t2 - t0)
                        runs["ours_write"].append(t3 - t0)
                for name, values in runs.items():
                    sums[name] += min(values)
            finally:
                world.close()
    assert writer.scenes == scenes * repeats
    return PerImage(images=scenes * views, **sums)


def test_per_image_throughput(machine, egl, tmp_path):
    report = machine
    kinds = ["tiny"] + (["egl"] if egl[0] else [])
    rows = []
    for kind in kinds:
        for (width, height), (scenes, views, repeats) in PER_IMAGE_PLAN.items():
            log(f"per image: {kind} {width}x{height}, {scenes} scenes x {views} views, best of {repeats}")
            with quiet_if(kind):
                r = measure_per_image(
                    kind, width, height, scenes, views, repeats, tmp_path / f"{kind}-{width}x{height}.mcap"
                )
            ms = lambda s: 1e3 * s / r.images  # noqa: E731 - per-image milliseconds
            bare_ips, ours_ips, write_ips = r.images / r.bare, r.images / r.ours, r.images / r.ours_write
            rows.append(
                f"| {kind} | {width}x{height} | {scenes} x {views} | {repeats} | {bare_ips:.1f} | {ours_ips:.1f} | "
                f"**{ours_ips / bare_ips:.2f}** | {'yes' if ours_ips / bare_ips >= GOAL else 'no'} | "
                f"{write_ips:.1f} | {write_ips / bare_ips:.2f} | "
                f"{ms(r.bare):.2f} / {ms(r.render - r.bare):.2f} / {ms(r.encode):.2f} / {ms(r.write):.2f} |"
            )
            assert r.bare > 0 and r.ours > 0
    if not egl[0]:
        rows.append(f"| egl | - | - | - | EGL: not available ({egl[1]}) | | | | | | |")
    report["per_image"] = [
        "## Per image: bare `getCameraImage` vs our per-view pipeline (same scenes, same worlds, same process)",
        "",
        "prism-clutter scenes, random training views, D415 intrinsics; each scene built once, then bare and ours",
        "timed alternately, best repeat per scene. *Ours* = `Renderer.render` (raw call + RGB/depth/ids conversion)",
        "+ `encode_scene` (PNG of RGB, depth, ids; protobuf messages). *+ MCAP write* adds `DatasetWriter.write` (zstd chunks).",
        "",
        f"| renderer | resolution | scenes x views | repeats | bare img/s | ours img/s | ours / bare (goal >= {GOAL}) | meets goal "
        "| ours + MCAP write img/s | (+ write) / bare | ms per image: bare / conversion / encode / write |",
        "|---|---|---|---|---:|---:|---:|---|---:|---:|---|",
        *rows,
        "",
    ]


# --- part 2: the whole command ------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    scenario: str
    preset: str
    scenes: int
    views: int | None = None  # None: the preset's
    workers: int = 1
    renderer: str = "tiny"
    demos: bool = True

    def argv(self, out: Path, ycb_root: Path | None) -> list[str]:
        args = [
            "render",
            "--scenario",
            self.scenario,
            "--preset",
            self.preset,
            "--scenes",
            str(self.scenes),
            "--workers",
            str(self.workers),
            "--renderer",
            self.renderer,
            "--seed",
            str(SEED),
            "--out",
            str(out),
        ]
        args += ["--views", str(self.views)] if self.views else []
        args += [] if self.demos else ["--no-demos"]
        args += ["--ycb-root", str(ycb_root)] if self.scenario.startswith("ycb") else []
        return args

    @property
    def view_count(self) -> int:
        return self.views or get_preset(self.preset).render.views_per_scene

    @property
    def size(self) -> tuple[int, int]:
        r = get_preset(self.preset).render
        return r.width, r.height


def commands(egl_loads: bool) -> list[Command]:
    if benchkit.SMOKE:  # the command with and without demos, prisms and YCB, on a scene or two (EGL: part 1)
        return [Command("prism-simple", "tiny", 2), Command("ycb-simple", "tiny", 1, demos=False)]
    cases = [
        Command("prism-simple", "tiny", 24),
        Command("prism-simple", "tiny", 24, workers=2),
        Command("prism-simple", "tiny", 24, demos=False),
        Command("ycb-simple", "tiny", 12),
        Command("ycb-simple", "tiny", 12, workers=2),
        Command("ycb-simple", "tiny", 12, demos=False),
        Command("prism-simple", "paper", 3, views=6),
        Command("prism-simple", "paper", 3, views=6, demos=False),
    ]
    if egl_loads:
        cases += [
            Command("prism-simple", "tiny", 24, renderer="egl"),
            Command("prism-simple", "tiny", 24, renderer="egl", demos=False),
            Command("prism-simple", "paper", 3, views=6, renderer="egl"),
            Command("prism-simple", "paper", 3, views=6, renderer="egl", demos=False),
        ]
    return cases


def run_command(cmd: Command, out: Path, ycb_root: Path | None) -> float:
    """Wall seconds of one `scenarios render` in a fresh interpreter; checks the dataset it wrote."""
    argv = [sys.executable, "-m", "scenarios.cli", *cmd.argv(out, ycb_root)]
    t = time.perf_counter()
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t
    assert proc.returncode == 0, f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
    summary = dataset_summary(out)
    assert summary["scenes"] == cmd.scenes
    assert summary["message_counts"][fmt.TOPIC_RGB] == cmd.scenes * cmd.view_count
    out.unlink()
    return wall


def bare_same_scenes(cmd: Command, ycb_root: Path | None, repeats: int = BARE_REPEATS) -> float:
    """Seconds of bare getCameraImage calls over the command's scenes and views (best repeat per scene).

    The scenes are rebuilt the way `render_scene` builds them (same seed sequence, build, light, views).
    """
    spec = get_scenario(cmd.scenario)
    library = YcbLibrary(ycb_root, report=False) if spec.object_set == "ycb" else None
    width, height = cmd.size
    intrinsics = CameraIntrinsics.d415(width, height)
    total = 0.0
    for k in range(cmd.scenes):
        rng = scene_rng(SEED, spec.name, k)
        world = World(renderer=cmd.renderer)
        try:
            build_scene(world, spec, rng, library)
            light = sample_light(rng)
            poses = [v.pose() for v in random_views(rng, cmd.view_count)]
            renderer = Renderer(world)
            renderer.raw(intrinsics, poses[0], light)  # warm-up, as in part 1
            best = float("inf")
            for _ in range(repeats):
                t = time.perf_counter()
                for pose in poses:
                    renderer.raw(intrinsics, pose, light)
                best = min(best, time.perf_counter() - t)
            total += best
        finally:
            world.close()
    return total


def startup_seconds(repeats: int = STARTUP_REPEATS) -> float:
    code = "import scenarios.cli, scenarios.scene, shared.dataset.writer"
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, capture_output=True)
        best = min(best, time.perf_counter() - t)
    return best


def test_command_throughput(machine, egl, ycb, tmp_path):
    report = machine
    ycb_root, ycb_note = ycb
    startup = startup_seconds()
    rows, bare_cache, skipped = [], {}, []
    for cmd in commands(egl[0]):
        if cmd.scenario.startswith("ycb") and ycb_root is None:
            skipped.append(f"{cmd.scenario} ({ycb_note})")
            continue
        log(f"command: {' '.join(cmd.argv(Path('OUT.mcap'), ycb_root))}")
        wall = min(run_command(cmd, tmp_path / "out.mcap", ycb_root) for _ in range(COMMAND_REPEATS))
        key = (cmd.scenario, cmd.preset, cmd.scenes, cmd.view_count, cmd.renderer)
        if key not in bare_cache:
            with quiet_if(cmd.renderer):
                bare_cache[key] = bare_same_scenes(cmd, ycb_root)
        images = cmd.scenes * cmd.view_count
        width, height = cmd.size
        bare_ips, ips = images / bare_cache[key], images / wall
        flags = (
            [f"--preset {cmd.preset}"]
            + ([f"--views {cmd.views}"] if cmd.views else [])
            + ([] if cmd.demos else ["--no-demos"])
        )
        rows.append(
            f"| {cmd.scenario} {' '.join(flags)} | {width}x{height} | {cmd.renderer} | "
            f"{cmd.scenes} x {cmd.view_count} | {cmd.workers} | {'on' if cmd.demos else 'off'} | {wall:.2f} | "
            f"{cmd.scenes / wall:.2f} | {ips:.1f} | {bare_ips:.1f} | {ips / bare_ips:.2f} |"
        )
    assert rows, "no command ran"
    report["command"] = [
        "## Whole command: `scenarios render` end to end",
        "",
        f"A fresh interpreter per run (`python -m scenarios.cli render ...`), best of {COMMAND_REPEATS} runs. The wall time includes",
        f"interpreter start-up and imports (alone: {startup:.2f} s), YCB library preparation, scene building with physics",
        "settling, rendering, PNG encoding, grasp demonstrations where *demos* is on, and writing the MCAP file.",
        "*Bare img/s* is getCameraImage alone on the very same scenes and views, rebuilt in this process.",
        f"YCB: {ycb_note}.",
        "",
        "| command | resolution | renderer | scenes x views | workers | demos | wall s | scenes/s | images/s | bare img/s (same scenes) | command / bare |",
        "|---|---|---|---|---:|---|---:|---:|---:|---:|---:|",
        *rows,
        *([f"| skipped: {s} | | | | | | | | | | |" for s in skipped]),
        "",
    ]
