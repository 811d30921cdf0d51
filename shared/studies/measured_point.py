"""A backbone measured as every study measures it (the convergence, privacy and bandwidth studies):
its novel views image by image, a dGrasp readout trained on it exactly as the comparison trains one,
and a grasp probe with the comparison's policy on held-out scenes of all four scenarios (the probe's
own seed stream, never test scenes). Each is a stage of the study, skipped when its result exists.

Files, under the study's run directory, for a point tagged TAG:
    points/TAG-nvs.json    PSNR and SSIM of every test image, and their means
    points/TAG/            the readout (model.safetensors)
    points/TAG-probe.json  strict success per object (and TAG-probe.json.episodes.jsonl while it runs)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.config.scenario_names import SCENARIOS
from shared.evaluation import seed_streams
from shared.studies.stages import Setup, train_grasp_model
from shared.studies.study import Study

PROBE_SCENE_SEED = seed_streams.PROBE  # the probe's scenes: a stream of their own (seed_streams)


@dataclass(kw_only=True)
class MeasuringStudy(Study):
    """A study whose points are backbones measured here."""

    setup: Setup
    views: int = 1
    policy: str  # the grasp probe's policy: the comparison's
    comparison: Path | None = None  # a comparison whose data (and some models) the study reuses


def measure(c: MeasuringStudy, tag: str, backbone: dict, manifest: dict, readout: str | None = None) -> dict:
    """The stages of one point: novel views of `backbone` on the data manifest's test sets, its
    readout trained on the manifest's demonstrations (or `readout`, one trained before on the same
    backbone) and its probe; returns the probe's result."""
    nvs = c.path("points", f"{tag}-nvs.json")
    c.stage(f"{tag}: novel views", nvs, lambda: evaluate_nvs_images(backbone, manifest["test"], c.views, nvs))
    model = c.stage(
        f"{tag}: grasp training",
        c.path("points", tag, "model.safetensors"),
        lambda: (
            readout
            or train_grasp_model(c.setup, Path(manifest["grasp"]), "dgrasp", c.views, backbone, c.path("points", tag))
        ),
    )
    probe = c.path("points", f"{tag}-probe.json")
    return c.stage(f"{tag}: probe", probe, lambda: evaluate_probe(c.setup, Path(model), c.policy, probe))


def evaluate_nvs_images(backbone: dict, tests: dict[str, str], views: int, out: Path) -> dict:
    """PSNR and SSIM of every test image (the paired differences need them image by image) and their
    means (LPIPS is left out: its weights cannot be had everywhere, and the curve's margins are in PSNR)."""
    import numpy as np
    import torch

    from shared.nerf.build import default_device
    from shared.nerf.checkpoints import load_backbone
    from shared.nerf.evaluate import evaluate_dataset

    device = default_device()
    model, _ = load_backbone(Path(backbone["checkpoint"]), device)
    images: list[dict[str, Any]] = []
    with torch.no_grad():
        for s in SCENARIOS:
            for score in evaluate_dataset(model, Path(tests[s]), views, device, None, None):
                images.append(
                    {
                        "scenario": s,
                        "scene": score.scene,
                        "target": score.target,
                        "psnr": score.psnr,
                        "ssim": score.ssim,
                    }
                )
    mean = {m: float(np.mean([i[m] for i in images])) for m in ("psnr", "ssim")}
    result = {"backbone": backbone["checkpoint"], "views": views, "mean": mean, "images": images}
    atomic_write_json(out, result)
    return result


def evaluate_probe(setup: Setup, grasp_model: Path, policy: str, out: Path) -> dict:
    """Strict success on the probe scenes of all four scenarios (one repeat: new scenes tell more than
    repeats of the same), journalled episode by episode."""
    from shared.config.policy import load_policy_config
    from shared.evaluation.episode import evaluate_scenarios
    from shared.evaluation.journal import EpisodeJournal
    from shared.evaluation.model_planner import model_planner_factory
    from shared.evaluation.outcomes import save_evaluation
    from shared.evaluation.workers import resolve_workers
    from shared.grasp.model import load_grasp_model
    from shared.nerf.build import default_device

    p = setup.preset
    model, _ = load_grasp_model(grasp_model, default_device())
    cfg = load_policy_config(policy, p.policy)
    scenes = {s: p.compare.probe_scenes for s in SCENARIOS}
    settings = {
        "grasp_model": str(grasp_model),
        "policy_name": policy,
        "policy": cfg.to_dict(),
        "scenes": scenes,
        "scene_seed": PROBE_SCENE_SEED,
        "repeats": 1,
        "width": p.render.width,
        "height": p.render.height,
    }
    journal = EpisodeJournal(out.with_name(out.name + ".episodes.jsonl"), settings)
    result = evaluate_scenarios(
        list(SCENARIOS),
        scenes,
        1,
        model_planner_factory(model, cfg),
        0,
        width=p.render.width,
        height=p.render.height,
        ycb_root=setup.ycb_root,
        scene_seed=PROBE_SCENE_SEED,
        journal=journal,
        workers=resolve_workers(setup.workers, sum(scenes.values()) - len(journal)),
    )
    result["settings"] = settings
    save_evaluation(out, result)
    journal.remove()
    return result


def reused_model(comparison: Path | None, backbone: str, views: int, out: Path) -> dict | None:
    """A comparison's `backbone` and its readout, described again in `out` (None without a comparison)."""
    if comparison is None:
        return None
    described = Path(comparison) / "backbones" / f"{backbone}.json"
    readout = Path(comparison) / "grasp" / backbone / "model.safetensors"
    if not described.is_file() or not readout.is_file():
        raise UserError(f"--data-from {comparison}: its {backbone} backbone or readout is not trained yet")
    model = {**json.loads(described.read_text()), "reused_from": str(comparison)}
    if int(model.get("views", 1)) != views:
        raise UserError(
            f"--data-from {comparison}: its {backbone} backbone has {model.get('views')} views, not {views}"
        )
    atomic_write_json(out, model)
    return {"backbone": model, "readout": str(readout)}
