"""The planners without a model: random poses, and the scripted planner on the scene's ground truth."""

import json

import numpy as np
import pytest

from shared.commands import main as fedgrasp
from shared.evaluation.baselines import ScriptedPlanner, baseline_factory, random_planner_factory
from shared.evaluation.episode import EpisodeConfig, evaluate_scenarios, run_episode
from shared.evaluation.episode_types import ScenePlanner
from shared.geometry.workspace import Workspace


def test_random_poses_fill_the_workspace_uniformly_and_follow_the_seed():
    box = Workspace()
    draws = [random_planner_factory(box)(7)([]).pose for _ in range(2)]
    assert np.array_equal(draws[0].position, draws[1].position)  # same seed, same first pose
    planner = random_planner_factory(box)(3)
    poses = [planner([]) for _ in range(3000)]
    pos = np.array([p.pose.position for p in poses])
    quat = np.array([p.pose.quaternion for p in poses])
    assert all(box.contains(x) for x in pos)
    lo, hi = np.array(box.lower), np.array(box.upper)
    assert np.allclose(pos.mean(0), (lo + hi) / 2, atol=0.02)  # uniform: mean at the centre ...
    assert np.allclose(pos.std(0), (hi - lo) / np.sqrt(12), rtol=0.06)  # ... and the uniform spread
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0)
    approach = np.array([p.pose.rotation[:, 2] for p in poses])  # uniform rotations: no preferred axis
    assert np.all(np.abs(approach.mean(0)) < 0.06)


def test_scripted_planner_is_shown_the_scene_and_lifts_every_lone_prism():
    planner = baseline_factory("scripted")(0)
    assert isinstance(planner, ScenePlanner) and not isinstance(random_planner_factory()(0), ScenePlanner)
    result = run_episode(EpisodeConfig("prism-simple", 0, seed=0), planner)
    assert result.score.rate("strict_success") == 1.0
    assert len(result.attempts) == result.objects  # one attempt per object, each lifted


def test_scripted_planner_without_a_scene_says_so():
    with pytest.raises(RuntimeError, match="not shown the scene"):
        ScriptedPlanner(0)([])


@pytest.mark.slow
def test_scripted_planner_grasps_most_ycb_objects(ycb_root):
    # objects the script has no lifting candidate for stay (a limit of the scenes' demonstrations too)
    result = evaluate_scenarios(["ycb-simple"], 3, 1, baseline_factory("scripted"), 0, ycb_root=str(ycb_root))
    assert result["scenarios"]["ycb-simple"]["strict_success"]["mean"] >= 0.5


def test_eval_grasp_baseline_writes_its_json(tmp_path):
    out = tmp_path / "random.json"
    args = ["eval-grasp", "--baseline", "random", "--scenarios", "prism-simple", "--scenes", "1", "--out", str(out)]
    assert fedgrasp(args) == 0
    result = json.loads(out.read_text())
    assert result["settings"]["baseline"] == "random" and result["scenarios"]["prism-simple"]["objects"] >= 1


@pytest.mark.parametrize(
    "args, words",
    [
        ([], ["--grasp-model", "--baseline"]),
        (["--baseline", "random", "--grasp-model", "m.safetensors"], ["either"]),
        (["--baseline", "random", "--policy-config", "mvnerf-dgrasp-1v"], ["baseline"]),
    ],
)
def test_eval_grasp_needs_one_planner(tmp_path, capsys, args, words):
    out = tmp_path / "x.json"
    assert fedgrasp(["eval-grasp", *args, "--scenes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words) and not out.exists()


def test_scene_counts_per_scenario_give_each_scenario_its_own_scenes():
    factory = baseline_factory("random")
    both = evaluate_scenarios(["prism-simple", "prism-clutter"], {"prism-simple": 2, "prism-clutter": 1}, 1, factory, 4)
    for name, count in (("prism-simple", 2), ("prism-clutter", 1)):
        alone = evaluate_scenarios([name], count, 1, factory, 4)
        assert both["scenarios"][name] == alone["scenarios"][name]
