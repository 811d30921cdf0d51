"""The CLIP grasp value readout Q_psi^CLIP (thesis eq. 5.1, figure 5.7): the dGrasp readout's
support-pose embeddings fused with CLIP's image and text vectors.

    emb (..., P=42, A=4, W)    -> SupportPoseBlock (as shared.grasp.readout) -> (..., P * pose_width)
    image (..., D), text (..., D), image * text
                               -> one Linear(D -> clip_width) each          -> (..., 3 * clip_width)
    concatenate                -> ScaleResBlock(P * pose_width + 3 * clip_width, hidden, mid)
                               -> ScaleResBlock(mid, mid, out)
                               -> ELU, Linear(out -> 1)

Sizes, where the thesis disagrees with itself: the text speaks of 768-D CLIP vectors projected to
512-D and three ResNet blocks; figure 5.7 gives the blocks' sizes exactly (srb_i = M x 64 +
3 x 64, srb_h = 512, srb_o = 128; then 128 -> 128 -> 64), i.e. 64-D projections and two blocks.
The defaults follow the figure (the only complete specification), with D = CLIP's joint space
(512 for ViT-B/32; shared.language.clip says why); every size is a config field. The image vector
is read once per candidate at its TCP's projection, not per support pose (thesis 5.2.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from shared.grasp.readout import ReadoutConfig, ScaleResBlock, SupportPoseBlock
from shared.nerf.activations import EAGER


@dataclass(frozen=True)
class ClipReadoutConfig:
    readout: ReadoutConfig = ReadoutConfig()  # the support-pose part, as dGrasp's
    clip_dim: int = 512  # CLIP's joint embedding width (ViT-B/32)
    clip_width: int = 64  # each CLIP vector's projection (figure 5.7)
    hidden: int = 512  # first block's hidden width (srb_h)
    mid: int = 128  # first block's output (srb_o), second block's input and hidden width
    out: int = 64  # second block's output


class ClipGraspValueReadout(nn.Module):
    def __init__(self, cfg: ClipReadoutConfig = ClipReadoutConfig(), embed_width: int = 128):
        super().__init__()
        r = cfg.readout
        self.cfg = cfg
        self.support_pose = SupportPoseBlock(r.num_activations, embed_width, r.pose_width)
        self.image = nn.Linear(cfg.clip_dim, cfg.clip_width)
        self.text = nn.Linear(cfg.clip_dim, cfg.clip_width)
        self.product = nn.Linear(cfg.clip_dim, cfg.clip_width)
        self.first = ScaleResBlock(r.num_poses * r.pose_width + 3 * cfg.clip_width, cfg.hidden, cfg.mid)
        self.second = ScaleResBlock(cfg.mid, cfg.mid, cfg.out)
        self.head = nn.Linear(cfg.out, 1)
        self.acts = EAGER  # shared.nerf.activations.use_activations swaps them for compilation

    def forward(self, emb: torch.Tensor, image: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """Grasp values (...,) from support-pose embeddings (..., P, A, W), the CLIP image vector
        at each candidate's TCP (..., D) and the prompt's text vector (..., D) or (D,)."""
        r = self.cfg.readout
        if emb.shape[-3:-1] != (r.num_poses, r.num_activations):
            raise ValueError(
                f"expected embeddings (..., {r.num_poses}, {r.num_activations}, W), got {tuple(emb.shape)}"
            )
        text = text.expand_as(image)
        poses = self.support_pose(emb).flatten(-2)
        clip = [self.image(image), self.text(text), self.product(image * text)]  # the block's ELU comes first
        h = self.second(self.first(torch.cat([poses, *clip], dim=-1)))
        return self.head(self.acts.elu(h)).squeeze(-1)
