"""Camera rays in the OpenCV convention, parametrised by depth along the optical axis.

A ray's direction has camera-frame z = 1, so the sample parameter t is the z-depth the
dataset stores, and near/far bounds are depths.
"""

from __future__ import annotations

import torch


def pixel_rays(K: torch.Tensor, world_from_camera: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and directions (B, N, 3) in the world for pixel coordinates uv (B, N, 2).

    K: (B, 3, 3); world_from_camera: (B, 4, 4); pixel centres at integer uv (OpenCV).
    """
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    cam = torch.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, torch.ones_like(uv[..., 0])], dim=-1)
    R, t = world_from_camera[:, :3, :3], world_from_camera[:, :3, 3]
    dirs = cam @ R.transpose(1, 2)
    return t[:, None, :].expand_as(dirs), dirs


def pixel_grid(height: int, width: int, device=None) -> torch.Tensor:
    """All pixel centres (H*W, 2) as (u, v), row-major."""
    v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], dim=-1).float()
