"""Planning grasps from calibrated images: the policy on a grasp model's value (thesis 3.2.4).

`plan_grasps` is what `fedgrasp plan`, the simulated evaluator and the tuner call: the image
features are computed once, then the implicit policy ascends the value from uniform candidates.
"""

from __future__ import annotations

import torch

from shared.config.policy import PolicyConfig
from shared.geometry.workspace import Workspace
from shared.grasp.language import LanguageInputs
from shared.grasp.model import GraspValueModel, observation_value_fn
from shared.grasp.policy import RankedGrasps, optimise


def plan_grasps(
    model: GraspValueModel,
    images: torch.Tensor,
    K: torch.Tensor,
    camera_from_world: torch.Tensor,
    cfg: PolicyConfig,
    seed: int,
    box: Workspace = Workspace(),
    chunk: int | None = None,
    initial: tuple[torch.Tensor, torch.Tensor] | None = None,
    language: LanguageInputs | None = None,
    compile: bool = False,
) -> RankedGrasps:
    """All candidates ranked by value, best first, for V views (V, 3, H, W) with K (V, 3, 3) and
    camera_from_world (V, 4, 4). Deterministic for a given seed. `initial`: the candidates to ascend
    from instead of uniform ones (`policy.optimise`). `language`: the prompt, for the clip variant. `compile`: the value step under torch.compile
    (`observation_value_fn`)."""
    device = next(model.parameters()).device
    with torch.no_grad():
        images, K, camera_from_world = images.to(device), K.to(device), camera_from_world.to(device)
        lang = language.to(device) if language is not None else None
        value_fn = observation_value_fn(model, images, K, camera_from_world, chunk, lang, compile)
    generator = torch.Generator().manual_seed(seed)
    return optimise(value_fn, box, cfg, generator=generator, device=device, initial=initial)


def grasps_json(ranked: RankedGrasps) -> list[dict]:
    """Ranked TCP poses in the world frame: position (m), quaternion (x, y, z, w), value."""
    return [
        {"rank": i + 1, "position": [float(x) for x in p], "quaternion_xyzw": [float(x) for x in q], "value": float(v)}
        for i, (p, q, v) in enumerate(zip(ranked.positions.cpu(), ranked.quaternions.cpu(), ranked.values.cpu()))
    ]
