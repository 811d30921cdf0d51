"""Support-pose embeddings: the frozen mVNeRF's activations at every SPD query (thesis eq. 3.18).

For candidate poses (B, N) the SPD gives B x N x 42 queries; all of them go through ONE
`model.query` call per chunk of candidates (the N * 42 queries are the field's query axis), on
image features the caller encoded once (`model.encode`) and reuses for every candidate and
policy step. Per query the four activations are stacked in the order

    0 f1_mean (view-mean of f1's output), 1 f2[0], 2 f2[1], 3 f2[2]

giving embeddings (B, N, 42, 4, W) with W the field width. Each candidate's embedding depends
only on its own pose (the field has no cross-query coupling), which `shared.grasp.gradients`
relies on.
"""

from __future__ import annotations

import torch

from shared.grasp.spd import SupportPoseGeometry, decompose
from shared.nerf.field import FieldActivations, SourceViews
from shared.nerf.model import MVNeRF

NUM_ACTIVATIONS = 4


def stack_activations(acts: FieldActivations) -> torch.Tensor:
    """(..., W) activations -> (..., 4, W) in the order [f1_mean, f2[0], f2[1], f2[2]]."""
    return torch.stack([acts.f1_mean, *acts.f2], dim=-2)


def support_embeddings(
    model: MVNeRF,
    sources: SourceViews,
    position: torch.Tensor,
    quaternion: torch.Tensor,
    geometry: SupportPoseGeometry = SupportPoseGeometry(),
    chunk: int | None = None,
    fine: bool = True,
) -> torch.Tensor:
    """Embeddings (B, N, 42, 4, W) of candidate poses (B, N, 3) / (B, N, 4) in the scenes `sources`.

    chunk: at most this many candidates (per batch element) per field call, to bound memory;
    None = all N in one call. fine: which of the two fields to read (the fine one by default).
    Differentiable in the poses; whether the backbone's weights get gradients is the caller's
    choice (freeze them with requires_grad_(False) for the grasp model).
    """
    B, N = position.shape[:2]
    if chunk is None or chunk >= N:
        return _embed(model, sources, position, quaternion, geometry, fine)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    parts = [
        _embed(model, sources, position[:, i : i + chunk], quaternion[:, i : i + chunk], geometry, fine)
        for i in range(0, N, chunk)
    ]
    return torch.cat(parts, dim=1)


def _embed(
    model: MVNeRF,
    sources: SourceViews,
    position: torch.Tensor,
    quaternion: torch.Tensor,
    geometry: SupportPoseGeometry,
    fine: bool,
) -> torch.Tensor:
    B, N = position.shape[:2]
    points, dirs = decompose(position, quaternion, geometry)  # (B, N, P, 3)
    P = points.shape[-2]
    acts = model.query_activations(sources, points.reshape(B, N * P, 3), dirs.reshape(B, N * P, 3), fine=fine)
    emb = stack_activations(acts)  # (B, N * P, 4, W)
    return emb.reshape(B, N, P, *emb.shape[-2:])
