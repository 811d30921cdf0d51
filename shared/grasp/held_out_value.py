"""Is the value model right? Two measurements on held-out demonstrations (no simulator).

- **Rank**: the demonstrated grasp's value against negatives drawn as in training
  (`losses.pose_negatives`: the first `near` perturbed around it, 2 cm / 15 deg, the rest
  uniform in the workspace), seen from the scene's first three views as the policy sees a scene
  (a 1-view model sums its per-view values, eq. 3.28). Per demonstration: the fraction of near
  and of uniform negatives valued at least as high (0: the demonstration beats them all).
- **Drift**: the policy's ascent started at the demonstration itself: how far its end lies from
  it (metres, and degrees up to the parallel-jaw gripper's symmetry: a half turn about the
  approach axis is the same grasp) and the value it gained. Small drift: a peak of the value sits at the
  demonstration; large drift: the landscape leads away from a grasp that works.

A model that ranks demonstrations well but drifts far has the right order and the wrong
landscape; one that ranks them badly has not learnt the grasps at all.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shared.config.policy import PolicyConfig
from shared.dataset import DatasetReader
from shared.geometry.transforms import axis_angle_to_quat, quat_angle, quat_multiply
from shared.geometry.workspace import Workspace
from shared.grasp.losses import pose_negatives
from shared.grasp.model import GraspValueModel, observation_value_fn
from shared.grasp.policy import optimise
from shared.nerf.data import view_tensors

OBSERVED_VIEWS = [0, 1, 2]  # a scene's first three views, as many as the evaluator's source views
HALF_TURN_Z = axis_angle_to_quat([0.0, 0.0, 1.0], math.pi)  # about the TCP's approach axis


def grasp_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Radians between two TCP rotations, the gripper's half-turn symmetry about z taken out."""
    return min(quat_angle(a, b), quat_angle(a, quat_multiply(b, HALF_TURN_Z)))


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"mean": math.nan, "median": math.nan, "n": 0}
    return {"mean": float(a.mean()), "median": float(np.median(a)), "n": int(a.size)}


def demonstration_diagnostics(
    model: GraspValueModel,
    paths: list[Path],
    policy: PolicyConfig,
    *,
    scenes: int | None = None,
    negatives: int = 191,
    near: int = 24,
    seed: int = 0,
    box: Workspace = Workspace(),
) -> dict[str, Any]:
    """Rank and drift of every demonstration in the first `scenes` scenes (all when None) of
    `paths`, with their means and medians; negatives drawn from `seed`."""
    generator = torch.Generator().manual_seed(seed)
    device = next(model.parameters()).device
    rows: list[dict[str, float]] = []
    for path in paths:
        reader = DatasetReader(path)
        for i in range(len(reader) if scenes is None else min(scenes, len(reader))):
            scene = reader.scene(i, views=OBSERVED_VIEWS)
            if not scene.demos:
                continue
            t = view_tensors(scene.views)
            with torch.no_grad():
                value_fn = observation_value_fn(
                    model, t["images"].to(device), t["K"].to(device), t["camera_from_world"].to(device)
                )
            for demo in scene.demos:
                rows.append(_one_demonstration(value_fn, demo.grasp, policy, negatives, near, generator, box))
    keys = ("beaten_by_near", "beaten_by_uniform", "best_of_all", "drift_m", "drift_deg", "value_gain")
    return {
        "demonstrations": len(rows),
        "negatives": {"total": negatives, "near": near},
        **{k: _summary([r[k] for r in rows]) for k in keys},
        "per_demonstration": rows,
    }


def _one_demonstration(value_fn, grasp, policy, negatives, near, generator, box) -> dict[str, float]:
    pos = torch.tensor(grasp.position, dtype=torch.float32)[None]
    quat = torch.tensor(grasp.quaternion, dtype=torch.float32)[None]
    neg_p, neg_q = pose_negatives(pos, quat, box, total=negatives, near=near, generator=generator)
    with torch.no_grad():
        demo_value = float(value_fn(pos, quat)[0])
        neg_values = value_fn(neg_p[0], neg_q[0])
    at_least = (neg_values >= demo_value).float()
    ranked = optimise(value_fn, box, policy, initial=(pos, quat))
    end_p, end_q = ranked.positions[0].double().numpy(), ranked.quaternions[0].double().numpy()
    return {
        "value": demo_value,
        "beaten_by_near": float(at_least[:near].mean()) if near else math.nan,
        "beaten_by_uniform": float(at_least[near:].mean()) if negatives > near else math.nan,
        "best_of_all": float(at_least.sum() == 0),
        "drift_m": float(np.linalg.norm(end_p - grasp.position)),
        "drift_deg": math.degrees(grasp_angle(end_q, np.asarray(grasp.quaternion))),
        "value_gain": float(ranked.values[0]) - demo_value,
    }
