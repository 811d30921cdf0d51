"""The pool / pool-fed / fed comparison (thesis 5.1.2): its stages and their order
(`run_comparison`), each a resumable `Study` stage (shared.compare.study).

Run directory:
    data/           sites/ (the sites' training data, shared cache), test-*.mcap, grasp-prism-simple.mcap
    runs/           pool/ (train-nerf run), pool-fed/ and fed/ (server run dirs), *.toml, *.log
    backbones/      NAME.json: the backbone checkpoint of each of pool, pool-fed, fed
    nvs/            NAME.json per backbone (per scenario and mean), NAME-renders/
    grasp/          NAME/ (train-grasp run), NAME-eval.json, NAME-landscape/
    timings.json    wall seconds per stage
    report.md
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import ClassVar

from shared.compare.reference import BACKBONES
from shared.compare.report import write_report
from shared.compare.study import Study, open_study
from shared.files import atomic_write_json
from shared.presets import Preset
from shared.scenario_names import SCENARIOS

FEDERATIONS = {"pool-fed": ["pooled", "pooled"], "fed": list(SCENARIOS)}
TEST_SEED, GRASP_SEED = 1, 2  # the sites' data uses seed 0; test and grasp sets are other scenes


@dataclass(kw_only=True)
class Comparison(Study):
    label: ClassVar[str] = "compare"
    preset: Preset
    only: tuple[str, ...] = BACKBONES
    ycb_root: str | None = None


def run_comparison(run_dir: Path, preset: Preset, only: tuple[str, ...], ycb_root: str | None, resume: bool) -> Path:
    """The comparison's stages in order (each skipped when its result exists); returns report.md."""
    open_study(run_dir, "compare.json", {"preset": preset.name}, resume)
    c = Comparison(run_dir, preset=preset, only=only, ycb_root=ycb_root)
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: render_data(c))
    backbones = {}
    for name in only:
        train = partial(train_pool, c, manifest) if name == "pool" else partial(train_federated, c, name)
        backbones[name] = c.stage(f"{name}: backbone", c.path("backbones", f"{name}.json"), train)
    for name, backbone in backbones.items():
        c.stage(
            f"{name}: novel views", c.path("nvs", f"{name}.json"), lambda: evaluate_nvs(c, name, backbone, manifest)
        )
        model = c.stage(
            f"{name}: grasp training",
            c.path("grasp", name, "model.safetensors"),
            lambda: train_grasp(c, name, backbone, manifest),
        )
        c.stage(
            f"{name}: grasp evaluation", c.path("grasp", f"{name}-eval.json"), lambda: evaluate_grasping(c, name, model)
        )
        c.stage(
            f"{name}: landscape",
            c.path("grasp", f"{name}-landscape", "landscapes.png"),
            lambda: draw_landscape(c, name, model, manifest),
        )
    return write_report(run_dir, preset, only)


def render_data(c: Comparison) -> dict:
    """The sites' training data (seed 0; `pooled` = the four files), test sets and the grasp set."""
    from scenarios.render import RenderJob, render_dataset
    from scenarios.site_data import site_datasets

    data, p = c.path("data"), c.preset
    sites = {s: str(site_datasets(s, p, 0, data / "sites", c.ycb_root)[0]) for s in SCENARIOS}
    tests = {}
    for s in SCENARIOS:
        path = data / f"test-{s}.mcap"
        if not path.exists():
            render_dataset(
                RenderJob(
                    s,
                    path,
                    p,
                    seed=TEST_SEED,
                    scenes=p.render.test_scenes,
                    test_views=True,
                    demos=False,
                    ycb_root=c.ycb_root,
                )
            )
        tests[s] = str(path)
    grasp = data / "grasp-prism-simple.mcap"
    if not grasp.exists():
        render_dataset(RenderJob("prism-simple", grasp, p, seed=GRASP_SEED, ycb_root=c.ycb_root))
    manifest = {"sites": sites, "test": tests, "grasp": str(grasp)}
    atomic_write_json(c.path("data", "manifest.json"), manifest)
    return manifest


def train_pool(c: Comparison, manifest: dict) -> dict:
    from shared.nerf.run import train_run

    run = c.path("runs", "pool")
    run.mkdir(parents=True, exist_ok=True)
    final = train_run(
        [Path(manifest["sites"][s]) for s in SCENARIOS],
        3,
        c.preset,
        run,
        epochs=c.preset.compare.rounds,
        resume=(run / "config.json").exists(),
    )
    out = {"checkpoint": str(final), "kind": "pool", "sites": 1, "epochs": c.preset.compare.rounds}
    atomic_write_json(c.path("backbones", "pool.json"), out)
    return out


def train_federated(c: Comparison, name: str) -> dict:
    from shared.compare.federate import run_federation

    c.path("runs").mkdir(parents=True, exist_ok=True)
    final = run_federation(
        name,
        FEDERATIONS[name],
        c.preset.name,
        c.preset.compare.rounds,
        c.path("data", "sites"),
        c.path("runs", name),
        c.ycb_root,
        c.preset.compare.round_timeout,
        c.path("runs", f"{name}.log"),
    )
    out = {"checkpoint": str(final), "kind": name, "sites": len(FEDERATIONS[name]), "rounds": c.preset.compare.rounds}
    atomic_write_json(c.path("backbones", f"{name}.json"), out)
    return out


def evaluate_nvs(c: Comparison, name: str, backbone: dict, manifest: dict) -> dict:
    import torch

    from shared.metrics.lpips import LpipsUnavailable, load_lpips
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.evaluate import evaluate_dataset, summarise
    from shared.nerf.run import default_device

    device = default_device()
    model, _ = load_backbone(Path(backbone["checkpoint"]), device)
    try:
        lpips_model, reason = load_lpips(None, device=device), None
    except LpipsUnavailable as e:
        lpips_model, reason = None, str(e)
    renders = c.path("nvs", f"{name}-renders")
    renders.mkdir(parents=True, exist_ok=True)
    per, scores = {}, []
    with torch.no_grad():
        for s in SCENARIOS:
            got = evaluate_dataset(model, Path(manifest["test"][s]), 3, device, renders, lpips_model)
            per[s] = summarise(got, reason)["mean"]
            scores += got
    out = {"backbone": name, "scenarios": per, "mean": summarise(scores, reason)["mean"], "lpips_unavailable": reason}
    atomic_write_json(c.path("nvs", f"{name}.json"), out)
    return out


def train_grasp(c: Comparison, name: str, backbone: dict, manifest: dict) -> Path:
    from shared.grasp.run import train_grasp_run

    run = c.path("grasp", name)
    run.mkdir(parents=True, exist_ok=True)
    final = train_grasp_run(
        [Path(manifest["grasp"])],
        "dgrasp",
        1,
        c.preset,
        run,
        backbone=Path(backbone["checkpoint"]),
        resume=(run / "config.json").exists(),
    )
    return final


def evaluate_grasping(c: Comparison, name: str, grasp_model: Path) -> dict:
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.planner import model_planner_factory
    from shared.grasp.model import load_grasp_model
    from shared.nerf.run import default_device

    model, _ = load_grasp_model(grasp_model, default_device())
    cc, r = c.preset.compare, c.preset.render
    result = evaluate_scenarios(
        list(SCENARIOS),
        cc.grasp_scenes,
        cc.grasp_repeats,
        model_planner_factory(model, c.preset.policy),
        seed=0,
        width=r.width,
        height=r.height,
        ycb_root=c.ycb_root,
    )
    result["settings"] = {
        "grasp_model": str(grasp_model),
        "policy": c.preset.policy.to_dict(),
        "scenes": cc.grasp_scenes,
        "repeats": cc.grasp_repeats,
    }
    atomic_write_json(c.path("grasp", f"{name}-eval.json"), result)
    return result


def draw_landscape(c: Comparison, name: str, grasp_model: Path, manifest: dict) -> Path:
    import torch

    from shared.dataset import DatasetReader
    from shared.grasp.landscape import landscapes, save_landscapes
    from shared.grasp.model import load_grasp_model, observation_value_fn
    from shared.nerf.data import view_tensors

    model, _ = load_grasp_model(grasp_model)
    reader = DatasetReader(Path(manifest["grasp"]))
    scene = next(sc for sc in (reader.scene(i, views=[0, 1, 2]) for i in range(len(reader))) if sc.demos)
    t = view_tensors(scene.views)
    fn = observation_value_fn(model, t["images"], t["K"], t["camera_from_world"])
    g = scene.demos[0].grasp
    pairs = (("t_x", "t_y"), ("t_x", "t_z"), ("t_y", "t_z"), ("r_x", "r_y"), ("t_z", "r_z"))
    result = landscapes(
        fn,
        torch.tensor(g.position, dtype=torch.float32),
        torch.tensor(g.quaternion, dtype=torch.float32),
        pairs=pairs,
        resolution=15,
    )
    out = c.path("grasp", f"{name}-landscape")
    save_landscapes(result, out, f"{name} dGrasp 1v")
    return out / "landscapes.png"
