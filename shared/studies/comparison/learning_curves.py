"""Learning curves of the comparison's pool model: is the backbone enough, is the readout trained
enough? Each point is a diagnosis (`shared.studies.comparison.diagnosis`: the value's ranks of held-out
demonstrations, and strict success from uniform candidates on held-out episodes) of a model from
the same run at an earlier point:

- readout: the pool dGrasp readout's own checkpoints at fractions of its steps (same backbone);
- backbone: a readout trained with the same settings on the pool backbone's checkpoint at a
  fraction of its steps.

The last point of both curves is the final model's diagnosis (`grasp/pool-diagnosis.json`).
"""

from __future__ import annotations

import re
from pathlib import Path

from shared.base.files import atomic_write_json
from shared.studies.stages import Setup, train_grasp_model


def checkpoint_at(run: Path, fraction: float) -> tuple[Path, int]:
    """The checkpoint of training run `run` whose step is nearest `fraction` of its last one."""
    found = sorted(
        (int(m.group(1)), p)
        for p in (run / "checkpoints").glob("step-*.safetensors")
        if (m := re.fullmatch(r"step-(\d+)\.safetensors", p.name))
    )
    if not found:
        raise FileNotFoundError(f"no checkpoints in {run / 'checkpoints'}")
    last = found[-1][0]
    step, path = min(found, key=lambda sp: abs(sp[0] - fraction * last))
    return path, step


def point_diagnosis(setup: Setup, grasp_model: Path, policy: str, held_out: Path) -> dict:
    """What a curve point keeps: the value's ranks and the policy's success from uniform starts."""
    from shared.studies.comparison.diagnosis import diagnose_model

    d = diagnose_model(setup, grasp_model, policy, held_out, starts=("uniform_start",))
    out = {k: d["value"][k]["mean"] for k in ("beaten_by_near", "beaten_by_uniform", "best_of_all")}
    if d["policy"]:
        out["strict_success"] = d["policy"]["uniform_start"]["mean"]["strict_success"]["mean"]
    return out


def learning_curves(
    setup: Setup, views: int, grasp_dir: Path, backbone_run: Path, demos: Path, policy: str, held_out: Path, out: Path
) -> dict:
    """Both curves of the pool model (grasp_dir: its readout run; backbone_run: its train-nerf run)."""
    c = setup.preset.compare
    readout = []
    for fraction in c.readout_curve:
        path, step = checkpoint_at(grasp_dir, fraction)
        readout.append({"fraction": fraction, "step": step, **point_diagnosis(setup, path, policy, held_out)})
    backbone = []
    for fraction in c.backbone_curve:
        path, step = checkpoint_at(backbone_run, fraction)
        run = grasp_dir.parent / f"{grasp_dir.name}-backbone-{step}"
        model = train_grasp_model(setup, demos, "dgrasp", views, {"checkpoint": str(path)}, run)
        backbone.append({"fraction": fraction, "step": step, **point_diagnosis(setup, model, policy, held_out)})
    result = {"readout": readout, "backbone": backbone, "final": str(grasp_dir.parent / "pool-diagnosis.json")}
    atomic_write_json(out, result)
    return result
