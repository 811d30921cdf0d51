"""NeRF's frequency positional encoding."""

from __future__ import annotations

import torch


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """[x, sin(2^k pi x), cos(2^k pi x) for k < frequencies] along the last axis."""
    if frequencies == 0:
        return x
    scales = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * torch.pi
    angles = x[..., None, :] * scales[:, None]  # (..., F, D)
    return torch.cat([x, torch.sin(angles).flatten(-2), torch.cos(angles).flatten(-2)], dim=-1)


def encoded_size(dims: int, frequencies: int) -> int:
    return dims * (1 + 2 * frequencies)
