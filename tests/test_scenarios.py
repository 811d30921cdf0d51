"""Scenario datasets rendered with the real command: layout, determinism, demonstrations."""

import logging
import subprocess
import sys

import numpy as np
import pytest

from scenarios.grasping import execute_grasp
from scenarios.scenario import SCENARIOS, rebuild_scene
from scenarios.world import World
from scenarios.ycb import YcbLibrary
from shared.dataset import DatasetReader
from shared.geometry.workspace import Workspace


def scene_signature(path):
    """Everything a scene holds, as comparable arrays."""
    reader = DatasetReader(path)
    out = []
    for i in range(len(reader)):
        s = reader.scene(i)
        out.append(
            (
                s.record,
                [(v.rgb, v.depth, v.ids, v.world_from_camera.as_array()) for v in s.views],
                [(d.object_index, d.trajectory) for d in s.demos],
            )
        )
    return out


def assert_same(a, b):
    assert len(a) == len(b)
    for (ra, va, da), (rb, vb, db) in zip(a, b):
        assert ra == rb
        for x, y in zip(va, vb):
            for p, q in zip(x, y):
                assert np.array_equal(p, q)
        for (oa, ta), (ob, tb) in zip(da, db):
            assert oa == ob and np.array_equal(ta, tb)


def test_every_scenario_renders_a_dataset(datasets):
    for scenario, path in datasets.items():
        reader = DatasetReader(path)
        assert reader.info["scenario"] == scenario and len(reader) == 4
        scene = reader.scene(3)
        assert len(scene.views) == 3 and 1 <= len(scene.record["objects"]) <= 5
        view = scene.views[0]
        assert view.rgb.shape == (60, 80, 3) and view.depth.shape == (60, 80) and view.ids.shape == (60, 80)
        visible = set(np.unique(view.ids)) - {0, 255}
        assert visible <= {o["index"] + 1 for o in scene.record["objects"]}


def test_simple_scenes_have_no_overlapping_objects(datasets, ycb_root):
    ycb = YcbLibrary(ycb_root, report=False)
    world = World()
    for scenario in ("prism-simple", "ycb-simple"):
        for record in DatasetReader(datasets[scenario]).records():
            rebuild_scene(world, record["objects"], ycb)
            for o in record["objects"]:
                pose = o["pose"]
                assert pose[2] < 0.12  # lying on the table, not stacked
            bodies = [o.body for o in world.objects]
            for i, a in enumerate(bodies):
                for b in bodies[i + 1 :]:
                    assert not world.p.getClosestPoints(a, b, 0.0), (
                        f"{scenario} scene {record['scene_index']}: objects touch"
                    )
    world.close()


def test_clutter_objects_stay_inside_the_workspace(datasets):
    ws = Workspace()
    for scenario in ("prism-clutter", "ycb-clutter"):
        records = list(DatasetReader(datasets[scenario]).records())
        for record in records:
            for o in record["objects"]:
                assert ws.contains(np.array(o["pose"][:3])), f"{scenario}: object outside the workspace"
        heights = [o["pose"][2] for r in records for o in r["objects"]]
        assert max(heights) > 0.03 or len(heights) < 3  # something is actually piled


@pytest.mark.slow
def test_stored_demonstrations_lift_their_object_again(datasets, ycb_root):
    ycb = YcbLibrary(ycb_root, report=False)
    world = World()
    lifted = total = 0
    for path in datasets.values():
        reader = DatasetReader(path)
        for i in range(len(reader)):
            scene = reader.scene(i, views=[])
            for demo in scene.demos:
                rebuild_scene(world, scene.record["objects"], ycb)
                outcome = execute_grasp(world, demo.grasp)
                total += 1
                lifted += outcome.success and outcome.object_index == demo.object_index
    world.close()
    assert total >= 20
    assert lifted / total >= 0.9, f"only {lifted}/{total} stored demonstrations lift their object"


def test_demonstration_trajectories(datasets):
    ws = Workspace()
    reader = DatasetReader(datasets["prism-simple"])
    n = 0
    for i in range(len(reader)):
        for demo in reader.scene(i, views=[]).demos:
            traj = demo.trajectory
            assert traj.shape[1] == 7 and len(traj) >= 6
            assert traj[0, 2] >= ws.height / 2  # starts in the upper half of the workspace
            assert np.allclose(traj[-5:], demo.grasp.as_array())  # grasp + held 4 more samples
            steps = np.linalg.norm(np.diff(traj[:, :3], axis=0), axis=1)
            assert steps.max() <= 0.15 * 30 / 240 + 1e-9  # speed limit at 8 Hz sampling
            n += 1
    assert n > 0


def test_kept_fraction_is_reported(datasets):
    from scenarios.cli import dataset_summary

    for path in datasets.values():
        s = dataset_summary(path)
        assert s["objects"] >= s["demos"] >= 0
        assert s["demo_kept_fraction"] == pytest.approx(s["demos"] / s["objects"], abs=1e-4)
    assert dataset_summary(datasets["prism-simple"])["demo_kept_fraction"] >= 0.8


RENDER = [sys.executable, "-m", "scenarios.cli", "render", "--scenes", "2", "--views", "2", "--seed", "3"]


@pytest.mark.slow
def test_rendering_is_deterministic_across_processes_and_workers(tmp_path, ycb_root):
    for scenario in ("prism-clutter", "ycb-simple"):
        paths = []
        for k, workers in enumerate(("1", "1", "2")):
            path = tmp_path / f"{scenario}-{k}.mcap"
            subprocess.run(
                RENDER
                + ["--scenario", scenario, "--ycb-root", str(ycb_root), "--workers", workers, "--out", str(path)],
                check=True,
                capture_output=True,
            )
            paths.append(path)
        first = scene_signature(paths[0])
        for other in paths[1:]:
            assert_same(first, scene_signature(other))


def test_different_seeds_give_different_scenes(tmp_path):
    from scenarios.cli import main

    sigs = []
    for seed in ("1", "2"):
        path = tmp_path / f"s{seed}.mcap"
        assert (
            main(
                [
                    "render",
                    "--scenario",
                    "prism-simple",
                    "--scenes",
                    "1",
                    "--views",
                    "1",
                    "--seed",
                    seed,
                    "--no-demos",
                    "--out",
                    str(path),
                ]
            )
            == 0
        )
        sigs.append(scene_signature(path))
    assert sigs[0][0][0]["objects"] != sigs[1][0][0]["objects"]


def test_test_views_dataset(tmp_path):
    from scenarios.cli import main

    path = tmp_path / "test.mcap"
    assert (
        main(
            ["render", "--scenario", "prism-simple", "--scenes", "1", "--test-views", "--no-demos", "--out", str(path)]
        )
        == 0
    )
    scene = DatasetReader(path).scene(0)
    assert [(v["polar"], v["azimuth"], v["label"]) for v in scene.record["views"]][:4] == [
        (45.0, -120.0, "source"),
        (45.0, 0.0, "source"),
        (45.0, 120.0, "source"),
        (55.0, -120.0, "target"),
    ]
    assert len(scene.views) == 9 and scene.demos == []


def test_ycb_fallbacks_are_reported_once(ycb_root, caplog):
    library = YcbLibrary(ycb_root)
    with caplog.at_level(logging.WARNING):
        first = library.asset("YcbHammer")  # no visual mesh, no texture
        library.asset("YcbHammer")
    hammer_lines = [r for r in caplog.records if "YcbHammer" in r.getMessage()]
    assert len(hammer_lines) == 1 and "collision mesh" in hammer_lines[0].getMessage()
    assert first.mesh.is_file() and first.texture is None and first.rgba != (1.0, 1.0, 1.0, 1.0)
    banana = library.asset("YcbBanana")  # full visual mesh and texture: decimation keeps UVs, texture downscaled
    assert banana.texture is not None and banana.fallbacks == ()
    drill = library.asset("YcbPowerDrill")  # visual mesh, no texture: decimated, plain colour
    faces = sum(1 for line in drill.mesh.read_text().splitlines() if line.startswith("f "))
    assert faces <= 2100


def test_scenarios_are_the_four_of_the_thesis():
    assert list(SCENARIOS) == ["prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter"]


def test_shards_hold_the_same_scenes_as_one_file(tmp_path):
    from scenarios.cli import main

    base = ["render", "--scenario", "prism-simple", "--views", "1", "--seed", "4", "--no-demos"]
    assert main(base + ["--scenes", "3", "--out", str(tmp_path / "all.mcap")]) == 0
    assert main(base + ["--scenes", "2", "--first-scene", "1", "--out", str(tmp_path / "shard.mcap")]) == 0
    whole, shard = scene_signature(tmp_path / "all.mcap"), scene_signature(tmp_path / "shard.mcap")
    assert_same(whole[1:], shard)
    assert [r["scene_index"] for r in DatasetReader(tmp_path / "shard.mcap").records()] == [1, 2]
