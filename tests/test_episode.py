"""Simulated grasp episodes: attempts, removal, stopping, scoring, evaluation JSON and recording."""

import json
import zlib

import numpy as np
import pytest
from mcap.reader import make_reader

from scenarios.demonstrations import prism_candidates
from scenarios.grasping import GraspSettings
from scenarios.prisms import PrismSpec, centred, shape_parts
from scenarios.renderer import Light
from scenarios.scenario import SCENARIOS, build_scene, get_scenario
from scenarios.scene import scene_rng
from scenarios.world import World
from shared.evaluation import recording
from shared.evaluation.episode import (
    EpisodeConfig,
    EpisodeScene,
    PlannedGrasp,
    eval_stream,
    evaluate_scenarios,
    open_scene,
    outcome_of,
    play_episode,
    run_episode,
)
from shared.evaluation.outcomes import EpisodeOutcome, load_episodes, save_evaluation
from shared.evaluation.recording import EpisodeRecorder
from shared.geometry import CameraIntrinsics, Pose
from shared.geometry.gripper import GripperConfig
from shared.geometry.transforms import matrix_to_quat

TOP_DOWN = matrix_to_quat(np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]))  # approach -z
HIGH_ABOVE = Pose(np.array([0.0, 0.0, 0.28]), TOP_DOWN)  # empty space, far above every object
INTO_TABLE = Pose(np.array([0.0, 0.0, -0.11]), TOP_DOWN)  # pre-grasp inside the table: fails at once
METRIC_KEYS = {"strict_success", "lifted_with_recovery", "percent_cleared"}


def block_scene(positions) -> EpisodeScene:
    """Hand-placed 10 x 3 x 4 cm blocks (one per xy), settled, observed at 80x60."""
    world = World()
    records = {}
    for xy in positions:
        spec = PrismSpec("block", "red", centred(shape_parts("block", 0.10, 0.0, 0.015, 0.04)))
        obj = world.add_prism(spec, Pose(np.array([xy[0], xy[1], 0.021]), np.array([0.0, 0.0, 0.0, 1.0])))
        records[obj.index] = {"kind": "prism", "name": "block", "prism": spec.to_record(), "index": obj.index}
    world.settle()
    return EpisodeScene(world, "prism-simple", 0, 0, records, Light((0.3, 0.2, 0.93)), CameraIntrinsics.d415(80, 60))


class ScriptedPlanner:
    """Plays a script of "good" (a scripted grasp of the remaining lowest-index object), "miss"
    (empty space) and "table"; keeps every observation it was shown."""

    def __init__(self, scene: EpisodeScene, script: list[str]):
        self.scene, self.script, self.seen = scene, list(script), []

    def __call__(self, views):
        self.seen.append(views)
        kind = self.script[len(self.seen) - 1]  # IndexError: called more often than scripted
        if kind == "good":
            world = self.scene.world
            obj = world.objects[0]
            parts = self.scene.objects[obj.index]["prism"]["parts"]
            grasps = prism_candidates(world, obj, parts, GraspSettings(), GripperConfig().tip_offset)
            values = np.linspace(1.0, 0.0, len(grasps))
            return PlannedGrasp(grasps[0], np.stack([g.as_array() for g in grasps]), values)
        return PlannedGrasp(HIGH_ABOVE if kind == "miss" else INTO_TABLE)


def play(positions, script, recorder=None):
    scene = block_scene(positions)
    planner = ScriptedPlanner(scene, script)
    try:
        return play_episode(scene, planner, recorder), planner, scene
    finally:
        scene.close()


def test_scripted_grasp_on_a_lone_prism_succeeds_and_removes_it():
    result, planner, scene = play([(0.0, 0.0)], ["good"])
    assert result.outcomes[0].lifted and result.outcomes[0].object_index == 0
    assert result.stages == ["lifted"] and len(result.attempts) == 1  # the scene is empty: done
    assert scene.objects == {} and scene.world.objects == []
    assert result.score.lifted_strict == 1 and result.score.rate("strict_success") == 1.0
    views = planner.seen[0]
    assert len(views) == 3 and views[0].rgb.shape == (60, 80, 3)
    assert any(1 in np.unique(v.ids) for v in views)  # the planner saw the block
    assert result.timings.planner_seconds >= 0 and result.timings.simulation_seconds > 0


def test_grasp_in_empty_space_fails_and_the_episode_stops_after_2n():
    result, planner, scene = play([(0.0, 0.0)], ["miss", "miss"])
    assert len(planner.seen) == 2 and len(result.attempts) == 2  # 2n attempts for n = 1
    assert [a.lifted for a in result.outcomes] == [False, False]
    assert result.stages == ["nothing-grasped"] * 2
    assert len(scene.world.objects) == 1  # nothing was removed
    s = result.score
    assert (s.objects, s.attempts, s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn) == (1, 2, 0, 0, 0)


def test_recovery_after_failures_counts_through_scoring():
    # n = 2: two misses use up the strict budget; two good grasps then clear the scene.
    result, planner, _ = play([(-0.1, 0.0), (0.1, 0.0)], ["miss", "table", "good", "good"])
    assert [a.lifted for a in result.outcomes] == [False, False, True, True]
    assert result.stages[:2] == ["nothing-grasped", "pregrasp-collision"]
    assert sorted(a.object_index for a in result.outcomes[2:]) == [0, 1]
    s = result.score
    assert (s.lifted_strict, s.lifted_with_recovery, s.cleared_vgn) == (0, 2, 0)  # VGN stops after 2 failures
    # re-rendered after every attempt: the lifted object is gone from the next observation
    first = result.outcomes[2].object_index
    assert all(first + 1 not in np.unique(v.ids) for v in planner.seen[3])
    assert any(first + 1 in np.unique(v.ids) for v in planner.seen[2])
    # per object: both lifted, neither within the strict budget of n = 2 attempts
    outcome = outcome_of(result, EpisodeConfig("prism-simple", 0, seed=0), repeat=1, planner_seed=7)
    assert outcome.score() == s
    assert [(o.index, o.label, o.lifted_at) for o in outcome.objects] == [
        (first, "red block", 2),
        (1 - first, "red block", 3),
    ]
    assert [o.strict(2) for o in outcome.objects] == [False, False]
    assert [o.with_recovery(2) for o in outcome.objects] == [True, True]
    record = outcome.to_record()
    assert [o["strict"] for o in record["objects"]] == [False, False] and record["planner_seed"] == 7
    assert EpisodeOutcome.from_record(json.loads(json.dumps(record))) == outcome
    # the miss 28 cm up is ~24 cm from the blocks' top edges; the scripted grasps close around them
    assert 0.2 < result.attempts[0].tcp_distance_m < 0.26
    assert result.attempts[2].tcp_distance_m < 0.02


def test_surface_distance_is_the_distance_to_the_nearest_face():
    world = World()
    try:
        assert world.surface_distance(np.zeros(3)) == float("inf")  # no objects
        spec = PrismSpec("block", "red", centred(shape_parts("block", 0.10, 0.0, 0.015, 0.04)))
        obj = world.add_prism(spec, Pose(np.array([0.0, 0.0, 0.02]), np.array([0.0, 0.0, 0.0, 1.0])))
        lo, hi = world.aabb(obj.body)
        top = float(hi[2])
        assert world.surface_distance(np.array([0.0, 0.0, top + 0.1])) == pytest.approx(0.1, abs=2e-3)
        assert world.surface_distance(np.array([float(hi[0]) + 0.15, 0.0, 0.02])) == pytest.approx(0.15, abs=2e-3)
        assert world.surface_distance(np.array([0.0, 0.0, 0.02])) == 0.0  # inside
    finally:
        world.close()


def test_evaluation_scenes_come_from_their_own_seed_stream():
    keys = {zlib.crc32(s.encode()) for s in SCENARIOS} | {zlib.crc32(eval_stream(s).encode()) for s in SCENARIOS}
    assert len(keys) == 2 * len(SCENARIOS)
    spec = get_scenario("prism-simple")
    world = World()
    try:
        dataset_scene = build_scene(world, spec, scene_rng(5, "prism-simple", 0), None)
    finally:
        world.close()
    scene = open_scene(EpisodeConfig("prism-simple", 0, seed=5))
    try:
        assert [o["pose"] for o in scene.objects.values()] != [o["pose"] for o in dataset_scene]
        again = open_scene(EpisodeConfig("prism-simple", 0, seed=5))
        assert [o["pose"] for o in again.objects.values()] == [o["pose"] for o in scene.objects.values()]
        again.close()
    finally:
        scene.close()


def test_run_episode_on_a_test_scene_uses_2n_attempts_when_every_grasp_fails():
    calls = []

    def planner(views):
        calls.append(len(views))
        return PlannedGrasp(INTO_TABLE)

    result = run_episode(EpisodeConfig("prism-clutter", 1, seed=0), planner)
    n = result.objects
    assert n >= 1 and len(result.attempts) == 2 * n and calls == [3] * (2 * n)
    assert set(result.stages) == {"pregrasp-collision"}
    assert result.score.attempts == 2 * n and result.score.lifted_with_recovery == 0


def test_tiny_evaluation_produces_the_issue_json(tmp_path, ycb_root):
    seeds = []

    def factory(seed):
        seeds.append(seed)
        return lambda views: PlannedGrasp(INTO_TABLE)

    out = evaluate_scenarios(
        ["prism-simple", "ycb-simple"],
        scenes=1,
        repeats=2,
        planner_factory=factory,
        seed=3,
        ycb_root=str(ycb_root),
        record_dir=tmp_path / "rec",
        progress=False,
    )
    out = json.loads(json.dumps(out))  # JSON-serialisable as is
    assert set(out) == {"scenarios", "mean", "episodes"}
    episodes = [EpisodeOutcome.from_record(r) for r in out["episodes"]]
    assert [(e.scenario, e.scene_index, e.repeat, e.planner_seed) for e in episodes] == [
        (s, 0, r, 3 + r) for s in ("prism-simple", "ycb-simple") for r in (0, 1)
    ]
    assert all(e.seed_stream == eval_stream(e.scenario) and e.scene_seed == 3 for e in episodes)
    for s in ("prism-simple", "ycb-simple"):  # the totals are the outcomes' (one path)
        mine = [e for e in episodes if e.scenario == s]
        assert sum(len(e.objects) for e in mine) == out["scenarios"][s]["objects"]
        assert sum(len(e.attempts) for e in mine) == out["scenarios"][s]["attempts"]
    assert all(o.lifted_at is None and not o.strict(len(e.objects)) for e in episodes for o in e.objects)
    labels = {
        s: {o.label for e in episodes if e.scenario == s for o in e.objects} for s in ("prism-simple", "ycb-simple")
    }
    assert all(label.startswith("Ycb") for label in labels["ycb-simple"])  # YCB names
    assert all(len(label.split()) == 2 for label in labels["prism-simple"])  # "<colour> <shape>"
    saved = save_evaluation(tmp_path / "eval.json", out)
    assert saved.name == "eval.episodes.jsonl.gz"
    assert json.loads((tmp_path / "eval.json").read_text())["episodes_file"] == saved.name
    assert load_episodes(tmp_path / "eval.json") == episodes
    assert saved.read_bytes() == (save_evaluation(tmp_path / "eval.json", out).read_bytes())  # deterministic bytes
    assert set(out["scenarios"]) == {"prism-simple", "ycb-simple"}
    assert seeds == [3, 4, 3, 4]  # repeat r plans with seed + r
    for block in [*out["scenarios"].values(), out["mean"]]:
        assert set(block) == METRIC_KEYS | {"objects", "attempts"}
        for m in METRIC_KEYS:
            assert set(block[m]) == {"mean", "std"} and block[m] == {"mean": 0.0, "std": 0.0}
        assert block["objects"] >= 2 and block["attempts"] == 2 * block["objects"]  # every grasp fails: 2n each
    assert out["mean"]["objects"] == sum(b["objects"] for b in out["scenarios"].values())
    files = sorted(p.name for p in (tmp_path / "rec").iterdir())
    assert files == [f"{s}-scene0000-repeat{r:02d}.mcap" for s in ("prism-simple", "ycb-simple") for r in (0, 1)]


def topic_counts(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        schemas = {s.name for s in summary.schemas.values()}
        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
        outcomes = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[recording.TOPIC_OUTCOME])]
    return counts, schemas, meta, outcomes


def test_recording_round_trip(tmp_path):
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    path = tmp_path / "episode.mcap"
    with EpisodeRecorder(path, top=2) as rec:
        result, _, _ = play([(0.0, 0.0)], ["miss", "good"], rec)
    assert [p.name for p in tmp_path.iterdir()] == ["episode.mcap"]  # no temporary file left
    counts, schemas, meta, outcomes = topic_counts(path)
    observations = len(result.attempts) + 1  # one per attempt plus the final state
    assert counts["/scene"] == observations
    for topic in ("/camera/rgb", "/camera/depth", "/camera/ids", "/camera/tf", "/camera/calibration"):
        assert counts[topic] == 3 * observations
    assert counts[recording.TOPIC_CANDIDATES] == counts[recording.TOPIC_GRASP] == counts[recording.TOPIC_OUTCOME] == 2
    assert {"foxglove.PosesInFrame", "foxglove.PoseInFrame", "foxglove.CompressedImage"} <= schemas
    assert [o["stage"] for o in outcomes] == ["nothing-grasped", "lifted"] and outcomes[1]["lifted"]
    assert outcomes[0]["values"] is None and outcomes[1]["values"] == [1.0, 0.5]  # top 2 of 3
    episode = meta[recording.METADATA_NAME]
    assert episode["lifted_with_recovery"] == 1 and episode["attempts"] == 2 and episode["observations"] == 3
    with open(path, "rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages(topics=[recording.TOPIC_CANDIDATES])]
    poses = PosesInFrame()
    poses.ParseFromString(msgs[1].data)
    assert len(poses.poses) == 2 and poses.frame_id == "world"
    assert msgs[1].log_time == recording.attempt_time(1)
    assert np.isclose(poses.poses[0].position.z, result.attempts[1].pose.position[2])


def test_a_failed_episode_leaves_no_recording(tmp_path):
    def broken(views):
        raise RuntimeError("planner crashed")

    scene = block_scene([(0.0, 0.0)])
    with pytest.raises(RuntimeError, match="planner crashed"), EpisodeRecorder(tmp_path / "x.mcap") as rec:
        play_episode(scene, broken, rec)
    scene.close()
    assert list(tmp_path.iterdir()) == []


def test_planned_grasp_from_the_policy_ranking():
    import torch

    from shared.evaluation.model_planner import planned_from_ranked
    from shared.grasp.policy import RankedGrasps

    ranked = RankedGrasps(
        torch.tensor([[0.1, 0.0, 0.05], [0.0, 0.2, 0.1], [0.0, 0.0, 0.2]]),
        torch.tensor([[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]),
        torch.tensor([3.0, 2.0, 1.0]),
    )
    planned = planned_from_ranked(ranked, keep=2)
    assert np.allclose(planned.pose.position, [0.1, 0.0, 0.05]) and planned.candidates.shape == (2, 7)
    assert planned.values.tolist() == [3.0, 2.0]
    with pytest.raises(ValueError):
        PlannedGrasp(HIGH_ABOVE, planned.candidates, np.zeros(3))
