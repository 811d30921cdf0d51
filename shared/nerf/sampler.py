"""Where along each ray the field is queried: stratified (coarse) and importance (fine) samples."""

from __future__ import annotations

import torch


def stratified_samples(
    near: float,
    far: float,
    count: int,
    batch_shape: tuple[int, ...],
    perturb: bool,
    generator: torch.Generator | None = None,
    device=None,
) -> torch.Tensor:
    """Depths (*batch_shape, count): one per equal bin of [near, far], uniform within it if `perturb`."""
    edges = torch.linspace(near, far, count + 1, device=device)
    lower, width = edges[:-1], edges[1:] - edges[:-1]
    u = (
        torch.rand(*batch_shape, count, generator=generator, device=device)
        if perturb
        else torch.full((*batch_shape, count), 0.5, device=device)
    )
    return lower + width * u


def importance_samples(
    t: torch.Tensor, weights: torch.Tensor, count: int, perturb: bool, generator: torch.Generator | None = None
) -> torch.Tensor:
    """`count` depths drawn from the piecewise-constant pdf the coarse `weights` define over `t`.

    Bins are the midpoints between coarse samples; returns the sorted union with `t`.
    """
    mids = 0.5 * (t[..., 1:] + t[..., :-1])
    w = weights[..., 1:-1].detach() + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, -1)], -1)
    shape = (*cdf.shape[:-1], count)
    u = (
        torch.rand(shape, generator=generator, device=t.device)
        if perturb
        else torch.linspace(0.0, 1.0, count, device=t.device).expand(shape)
    )
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = torch.gather(cdf, -1, idx - 1), torch.gather(cdf, -1, idx)
    b0, b1 = torch.gather(mids, -1, idx - 1), torch.gather(mids, -1, idx)
    frac = torch.where(c1 - c0 < 1e-8, torch.zeros_like(u), (u - c0) / (c1 - c0))
    fine = (b0 + frac * (b1 - b0)).detach()
    return torch.sort(torch.cat([t, fine], -1), -1).values
