"""TensorBoard events beside metrics.jsonl: the same points as the lines, and after a resume no
step twice (the events a killed run wrote past its checkpoint are purged, as its lines are)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_nerf_training import tiny

import shared.nerf.backbone_run as run_module
from scenarios.cli import main as scenarios
from server.round_log import round_events
from shared.engine.events import EventLog, read_scalars
from shared.evaluation.outcomes import ObjectOutcome, RunningRates, events_folder
from shared.nerf.backbone_run import train_run


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("events") / "one.mcap"
    argv = ["render", "--scenario", "prism-simple", "--scenes", "1", "--views", "4", "--no-demos", "--out", str(path)]
    assert scenarios(argv) == 0
    return path


def lines(run_dir):
    return [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_resumed_training_shows_each_step_once_with_the_lines_values(scene_file, tmp_path, monkeypatch):
    preset = tiny(log_every=1, checkpoint_every=3)
    real_save = run_module.save_backbone

    def killed_before_the_last_checkpoint(stem, model, sidecar):
        if stem.name == "step-0000006":
            raise KeyboardInterrupt  # steps 4-6 were logged (lines and events) and are lost with the kill
        return real_save(stem, model, sidecar)

    monkeypatch.setattr(run_module, "save_backbone", killed_before_the_last_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train_run([scene_file], 1, preset, tmp_path / "run", steps=6, seed=3)
    first = read_scalars(tmp_path / "run")["train/loss"]
    assert [s for s, _ in first] == [1, 2, 3, 4, 5, 6]
    monkeypatch.setattr(run_module, "save_backbone", real_save)
    train_run([scene_file], 1, preset, tmp_path / "run", resume=True, seed=3)
    shown = read_scalars(tmp_path / "run")
    expected = lines(tmp_path / "run")
    assert [s for s, _ in shown["train/loss"]] == [x["step"] for x in expected] == [1, 2, 3, 4, 5, 6]
    assert [v for _, v in shown["train/loss"]] == pytest.approx([x["loss"] for x in expected], rel=1e-6)
    assert [s for s, _ in shown["lr/group0"]] == [1, 2, 3, 4, 5, 6]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    pictures = EventAccumulator(str(tmp_path / "run"), size_guidance={"images": 0})
    pictures.Reload()  # a render of the first training view at each checkpoint (3, then 6 after the resume)
    assert [e.step for e in pictures.Images("render/first_view")] == [3, 6]


def round_line(at, loss):
    site = {"node": 7, "status": "accepted", "weight": 4, "metrics": {"site-index": 0, "loss": loss}}
    return {"round": at, "clients": [site, {"node": 9, "status": "no reply"}], "round_seconds": 2.0 + at}


def test_server_rounds_as_scalars_and_a_resumed_server_replaces_the_rounds_it_redoes(tmp_path):
    # whatever writers this process opened before: the two here get consecutive counters, and
    # the resumed one's must still be read last (a counter of 10 sorts before 9 as text)
    from torch.utils.tensorboard import SummaryWriter

    for k in range(1000):
        SummaryWriter(str(tmp_path / f"scratch{k}")).close()
        counter = int(next((tmp_path / f"scratch{k}").glob("events.out.tfevents.*")).name.split(".")[-1])
        if len(str(counter + 2)) > len(str(counter + 1)):
            break  # the next two writers get e.g. 9 and 10
    events = EventLog(tmp_path)
    for at in range(4):
        round_events(events, round_line(at, 1.0 + at))
    events.close()
    events = EventLog(tmp_path, resumed_at=1)  # killed after round 3, resumed from round 1's checkpoint
    for at in (2, 3):
        round_events(events, round_line(at, 10.0 + at))
    events.close()
    shown = read_scalars(tmp_path)
    assert shown["site0/loss"] == [(0, 1.0), (1, 2.0), (2, 12.0), (3, 13.0)]
    assert shown["round/sites/accepted"] == [(0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0)]
    assert [s for s, _ in shown["round/sites/no_reply"]] == [0, 1, 2, 3]
    assert shown["round/round_seconds"][-1] == (3, 5.0)


def test_an_evaluation_shows_each_scenarios_running_rates(tmp_path):
    from shared.evaluation.outcomes import EpisodeOutcome

    def episode(scene, lifted):
        objects = tuple(ObjectOutcome(i, f"o{i}", at) for i, at in enumerate(lifted))
        return EpisodeOutcome("prism-simple", scene, scene, "s", 0, 0, objects, ())

    rates = RunningRates(tmp_path / "pool-eval.json")
    for scene, lifted in enumerate([(0, None), (3, 1)]):  # 2 objects each: strict needs attempt < 2, recovery < 4
        rates(episode(scene, lifted))
    rates.close()
    shown = read_scalars(events_folder(tmp_path / "pool-eval.json"))
    assert shown["eval/prism-simple/strict_success"] == [(1, 0.5), (2, 0.5)]
    assert shown["eval/prism-simple/lifted_with_recovery"] == [(1, 0.5), (2, 0.75)]


def test_a_novel_view_evaluation_shows_its_first_render_beside_the_truth(tmp_path):
    import torch
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from shared.config.presets import get_preset
    from shared.nerf.evaluate import evaluate_dataset
    from shared.nerf.model import MVNeRF

    data = tmp_path / "test.mcap"
    argv = ["render", "--scenario", "prism-simple", "--scenes", "1", "--test-views", "--no-demos", "--out", str(data)]
    assert scenarios(argv) == 0
    events, shown = EventLog(tmp_path / "run"), []
    torch.manual_seed(0)

    def first(scenario, image):
        shown.append(image)
        events.image(f"nvs/{scenario}", 3, image)

    scores = evaluate_dataset(MVNeRF(get_preset("tiny").nerf), data, 1, torch.device("cpu"), None, on_first=first)
    events.close()
    assert len(scores) == 6 and len(shown) == 1  # six targets scored, one picture: render | depth | truth
    h, w = 60, 80
    assert shown[0].shape == (h, 3 * w, 3) and shown[0].dtype == np.uint8
    from shared.dataset import DatasetReader

    scene = DatasetReader(data).scene(0)
    assert any(np.array_equal(shown[0][:, 2 * w :], v.rgb) for v in scene.views)  # the truth is a real view
    accumulator = EventAccumulator(str(tmp_path / "run"), size_guidance={"images": 0})
    accumulator.Reload()
    assert accumulator.Tags()["images"] == ["nvs/prism-simple"]
    (picture,) = accumulator.Images("nvs/prism-simple")
    assert (picture.step, picture.width, picture.height) == (3, 3 * w, h)


@pytest.mark.timeout(60)
def test_an_event_file_dated_ahead_of_the_clock_is_named_and_the_writer_starts(tmp_path, capsys):
    import socket
    import time

    ahead = int(time.time()) + 3600  # copied from a machine whose clock is an hour ahead
    (tmp_path / f"events.out.tfevents.{ahead}.{socket.gethostname()}.1.0").write_bytes(b"")
    started = time.monotonic()
    events = EventLog(tmp_path, resumed_at=3)
    events.scalars(4, {"loss": 0.5})
    events.close()
    assert time.monotonic() - started < 10
    err = capsys.readouterr().err
    assert f"tfevents.{ahead}" in err and "ahead of this clock" in err and len(err.strip().splitlines()) == 1
    assert read_scalars(tmp_path)["loss"] == [(4, 0.5)]
