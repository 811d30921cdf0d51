"""Volume rendering (thesis eq. 2.3, 2.4): colour, depth and weights from densities along rays."""

from __future__ import annotations

from dataclasses import dataclass

import torch

FAR_DELTA = 1e10  # the last sample's interval extends to infinity


@dataclass
class RenderResult:
    rgb: torch.Tensor  # (..., 3)
    depth: torch.Tensor  # (...,) expected depth, sum_i w_i t_i
    opacity: torch.Tensor  # (...,) sum_i w_i
    weights: torch.Tensor  # (..., S)
    t: torch.Tensor  # (..., S) the sample depths


def volume_render(density: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, ray_scale: torch.Tensor) -> RenderResult:
    """density (..., S) >= 0, rgb (..., S, 3), t (..., S) sorted depths, ray_scale (...,) = |direction|.

    alpha_i = 1 - exp(-sigma_i delta_i) with delta_i the metric length of sample i's interval;
    w_i = alpha_i prod_{j<i} (1 - alpha_j) = alpha_i exp(-sum_{j<i} sigma_j delta_j).
    """
    delta = torch.cat([t[..., 1:] - t[..., :-1], torch.full_like(t[..., :1], FAR_DELTA)], -1) * ray_scale[..., None]
    optical_depth = density * delta
    alpha = 1.0 - torch.exp(-optical_depth)
    # T_i = exp(-sum_{j<i} sigma_j delta_j): exact, no epsilon accumulating along the ray
    before = torch.cat([torch.zeros_like(optical_depth[..., :1]), torch.cumsum(optical_depth[..., :-1], -1)], -1)
    weights = alpha * torch.exp(-before)
    return RenderResult(
        rgb=(weights[..., None] * rgb).sum(-2),
        depth=(weights * t).sum(-1),
        opacity=weights.sum(-1),
        weights=weights,
        t=t,
    )
