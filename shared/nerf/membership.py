"""A membership-inference attack on a backbone: does the model reconstruct the images it was trained
on better than images of the same scenario it never saw?

Each image of a scene is rendered from its nearest other view (by camera axis, the 1-view protocol
of `shared.nerf.evaluate`) and scored by its mean squared error. Members: scenes of a site's
training dataset; non-members: scenes of the same scenario rendered by the same cameras from
another seed. The attack guesses "member" below a loss threshold; its AUC over all thresholds is
the chance that a random member image has the lower loss than a random non-member one
(Mann-Whitney's U over the product of the counts; 0.5: the losses tell nothing). Images of one
scene share its objects, so the interval is a bootstrap over scenes (scipy.stats.bootstrap, each
group resampled on its own), not over images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from shared.base.errors import UserError
from shared.dataset import DatasetReader
from shared.nerf.data import view_tensors
from shared.nerf.evaluate import nearest_source, render_view
from shared.nerf.model import MVNeRF


@dataclass(frozen=True)
class ImageLoss:
    scene: int
    view: int
    mse: float


def image_losses(model: MVNeRF, path: Path, scenes: int, device: torch.device, progress=None) -> list[ImageLoss]:
    """The per-image reconstruction loss of the first `scenes` scenes of `path` (every view)."""
    reader = DatasetReader(path)
    if len(reader) < scenes:
        raise UserError(f"{path} holds {len(reader)} scenes; the attack asks for {scenes}")
    model.eval()  # the encoder's BatchNorm on its running statistics, as a deployed model renders
    out = []
    for i in range(scenes):
        scene = reader.scene(i)
        tensors = {k: v.to(device) for k, v in view_tensors(scene.views).items()}
        for t in range(len(scene.views)):
            source = nearest_source(scene, [s for s in range(len(scene.views)) if s != t], t)
            idx = torch.tensor([source], device=device)
            with torch.inference_mode():
                encoded = model.encode(
                    tensors["images"][idx][None], tensors["K"][idx][None], tensors["camera_from_world"][idx][None]
                )
            H, W = scene.views[t].rgb.shape[:2]
            rgb, _ = render_view(model, encoded, tensors["K"][t], tensors["world_from_camera"][t], H, W)
            truth = scene.views[t].rgb.astype(np.float64) / 255.0
            out.append(ImageLoss(i, t, float(np.mean((rgb.astype(np.float64) - truth) ** 2))))
            if progress is not None:
                progress.update(1)
    return out


def auc(members: np.ndarray, non_members: np.ndarray) -> float:
    """P(a member's loss < a non-member's), ties counted half (Mann-Whitney's U / (n m))."""
    u = stats.mannwhitneyu(non_members, members, alternative="two-sided").statistic
    return float(u) / (len(members) * len(non_members))


def attack(members: list[ImageLoss], non_members: list[ImageLoss], confidence: float = 0.9, seed: int = 0) -> dict:
    """The attack's AUC with a scene-bootstrap interval, and the losses' summaries."""
    by_scene = lambda losses: {s: np.array([x.mse for x in losses if x.scene == s]) for s in {x.scene for x in losses}}  # noqa: E731
    m, n = by_scene(members), by_scene(non_members)
    if len(m) < 2 or len(n) < 2:
        raise UserError("the attack needs at least two member and two non-member scenes")
    flat = lambda groups, keys: np.concatenate([groups[int(k)] for k in keys])  # noqa: E731
    value = auc(flat(m, list(m)), flat(n, list(n)))
    res = stats.bootstrap(
        (np.array(sorted(m)), np.array(sorted(n))),
        lambda a, b: auc(flat(m, a), flat(n, b)),
        vectorized=False,
        n_resamples=1000,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if np.isnan(low):  # every resample gave the same AUC (e.g. 1: no member's loss above any non-member's)
        low, high = float(np.min(res.bootstrap_distribution)), float(np.max(res.bootstrap_distribution))
    summary = lambda losses: {"images": len(losses), "mean_mse": float(np.mean([x.mse for x in losses]))}  # noqa: E731
    return {
        "auc": value,
        "low": low,
        "high": high,
        "confidence": confidence,
        "members": {**summary(members), "scenes": len(m)},
        "non_members": {**summary(non_members), "scenes": len(n)},
    }
