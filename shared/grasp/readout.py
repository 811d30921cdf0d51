"""The grasp value readout Q_psi (thesis 3.2.3, figure 3.6): support-pose embeddings -> one scalar.

    emb (..., P=42, A=4, W)
      -> SupportPoseBlock, shared by all P support poses:
           per activation a: ELU(Linear_a(W -> pose_width)); concatenate (A * pose_width);
           Linear(A * pose_width -> pose_width)
      -> concatenate over the P poses (P * pose_width)
      -> ScaleResBlock(P * pose_width, hidden, out) with a projecting linear shortcut
      -> ResBlock(out)
      -> ELU, Linear(out -> 1)  => (...,)

The residual blocks are pre-activation (x -> ELU -> Linear -> ELU -> Linear, plus shortcut), so
every linear layer is followed by exactly one ELU before the next one. All nonlinearities are
ELU: the trajectory loss differentiates dQ/d(embedding) with respect to the weights, and ELU's
second derivative exists everywhere (ReLU's is zero almost everywhere). Each leading index of
`emb` is an independent candidate: Q[m] depends only on emb[m].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from shared.nerf.activations import EAGER


@dataclass(frozen=True)
class ReadoutConfig:
    pose_width: int = 64  # support-pose block width (per activation and after fusing them)
    hidden: int = 128  # ScaleResBlock hidden width (srb_h)
    out: int = 64  # ScaleResBlock output width (srb_o) and the residual block's width
    num_poses: int = 42  # support poses per candidate (the SPD's size)
    num_activations: int = 4  # activations per support pose


class SupportPoseBlock(nn.Module):
    """(..., A, W) embeddings of one support pose -> (..., pose_width)."""

    def __init__(self, num_activations: int, embed_width: int, width: int):
        super().__init__()
        self.per_activation = nn.ModuleList(nn.Linear(embed_width, width) for _ in range(num_activations))
        self.fuse = nn.Linear(num_activations * width, width)
        self.acts = EAGER  # shared.nerf.activations.use_activations swaps them for compilation

    def forward(self, emb: torch.Tensor) -> torch.Tensor:
        # unbind, not emb[..., a, :]: the backward of A selections builds A zero tensors of emb's
        # full size (a tenth of a policy step at small), unbind's backward stacks once; equal bits
        elu = self.acts.elu
        parts = [elu(layer(x)) for x, layer in zip(emb.unbind(-2), self.per_activation, strict=True)]
        return self.fuse(torch.cat(parts, dim=-1))


class ScaleResBlock(nn.Module):
    """Pre-activation residual MLP block from `size_in` to `size_out`; a linear projection shortcut
    when the sizes differ, the identity otherwise."""

    def __init__(self, size_in: int, size_hidden: int, size_out: int):
        super().__init__()
        self.fc0 = nn.Linear(size_in, size_hidden)
        self.fc1 = nn.Linear(size_hidden, size_out)
        self.shortcut = nn.Linear(size_in, size_out, bias=False) if size_in != size_out else nn.Identity()
        self.acts = EAGER

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        elu = self.acts.elu
        return self.shortcut(x) + self.fc1(elu(self.fc0(elu(x))))


class GraspValueReadout(nn.Module):
    def __init__(self, cfg: ReadoutConfig = ReadoutConfig(), embed_width: int = 128):
        super().__init__()
        self.cfg = cfg
        self.support_pose = SupportPoseBlock(cfg.num_activations, embed_width, cfg.pose_width)
        self.scale = ScaleResBlock(cfg.num_poses * cfg.pose_width, cfg.hidden, cfg.out)
        self.res = ScaleResBlock(cfg.out, cfg.out, cfg.out)
        self.head = nn.Linear(cfg.out, 1)
        self.acts = EAGER

    def forward(self, emb: torch.Tensor) -> torch.Tensor:
        """Grasp values (...,) of candidates with embeddings (..., num_poses, num_activations, W)."""
        P, A = self.cfg.num_poses, self.cfg.num_activations
        if emb.shape[-3:-1] != (P, A):
            raise ValueError(f"expected embeddings (..., {P}, {A}, W), got {tuple(emb.shape)}")
        h = self.support_pose(emb).flatten(-2)  # (..., P * pose_width), pose-major
        h = self.res(self.scale(h))
        return self.head(self.acts.elu(h)).squeeze(-1)
