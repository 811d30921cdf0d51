"""Synthetic observations for grasp-model tests: random images seen by known cameras."""

import torch

DT = torch.float64


def tiny_scene(B=2, V=2, H=24, W=32, seed=0):
    """Random images and cameras 0.8 m above the workspace looking down (+z of the camera = -z world)."""
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(B, V, 3, H, W, generator=gen, dtype=DT)
    K = torch.tensor([[30.0, 0, W / 2 - 0.5], [0, 30.0, H / 2 - 0.5], [0, 0, 1]], dtype=DT).expand(B, V, 3, 3)
    cfw = torch.eye(4, dtype=DT).repeat(B, V, 1, 1)
    cfw[..., :3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=DT))
    cfw[..., 0, 3] = torch.linspace(-0.1, 0.1, V, dtype=DT)
    cfw[..., 2, 3] = 0.8
    return images, K, cfw
