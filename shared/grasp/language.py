"""The language-conditioned grasp value (thesis 5.2, eq. 5.1): what the CLIP readout reads besides
the support-pose embeddings, and the pose-gradient plumbing for it.

Per observation: the CLIP patch grid of the (single) source view, that view's calibration, and the
prompt's text vector. Per candidate: the grid read at the projection of its TCP position into that
view (shared.language.clip.sample_grid). The value therefore depends on the pose through the
support-pose embeddings *and* through that projection; the trajectory loss and the policy see both.
For the Jacobian path (shared.grasp.gradients) the two are one flat vector per candidate,
[embeddings, image vector], which `FusedReadout` splits again.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from shared.language.clip import Clip, sample_grid


@dataclass
class LanguageInputs:
    grid: torch.Tensor  # (B, 7, 7, D) CLIP patch embeddings of each observation's source view
    K: torch.Tensor  # (B, 3, 3) that view's intrinsics
    camera_from_world: torch.Tensor  # (B, 4, 4)
    height: int
    width: int
    text: torch.Tensor  # (B, D) the prompts' text vectors

    def to(self, device: torch.device | str) -> LanguageInputs:
        move = lambda t: t.to(device)  # noqa: E731
        return LanguageInputs(
            move(self.grid), move(self.K), move(self.camera_from_world), self.height, self.width, move(self.text)
        )


def project(position: torch.Tensor, K: torch.Tensor, camera_from_world: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates (B, N, 2) of world points (B, N, 3) in cameras (B, 3, 3), (B, 4, 4) (OpenCV
    convention: +z forward). Points behind the camera are clamped to a depth of 1 mm (they read the
    grid's border)."""
    cam = position @ camera_from_world[:, :3, :3].transpose(1, 2) + camera_from_world[:, None, :3, 3]
    pix = cam @ K.transpose(1, 2)
    return pix[..., :2] / pix[..., 2:3].clamp_min(1e-3)


def tcp_image_vectors(inputs: LanguageInputs, position: torch.Tensor) -> torch.Tensor:
    """(B, N, D): each candidate's CLIP image vector, read at its TCP's projection."""
    uv = project(position, inputs.K, inputs.camera_from_world)
    return sample_grid(inputs.grid, uv, inputs.height, inputs.width)


class FusedReadout(nn.Module):
    """The CLIP readout as a function of one flat vector per candidate, [embeddings (P*A*W), image (D)],
    with the prompts' text vectors fixed: the form `shared.grasp.gradients` differentiates."""

    def __init__(self, readout: nn.Module, text: torch.Tensor, embedding_shape: tuple[int, int, int]):
        super().__init__()
        self.readout, self.text, self.shape = readout, text, embedding_shape

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        n = self.shape[0] * self.shape[1] * self.shape[2]
        emb = fused[..., :n].unflatten(-1, self.shape)
        text = self.text.view(self.text.shape[0], *([1] * (fused.dim() - 2)), -1)
        return self.readout(emb, fused[..., n:], text)


def fused(embeddings: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """[embeddings (..., P, A, W) flattened, image vector (..., D)] -> (..., P*A*W + D)."""
    return torch.cat([embeddings.flatten(-3), image], dim=-1)


def observation_language(
    clip: Clip, images: torch.Tensor, K: torch.Tensor, camera_from_world: torch.Tensor, query: str
):
    """The clip variant's inputs for one observation of V views (V, 3, H, W) and a prompt (without
    its article): each view's patch grid, its calibration and the prompt's text vector."""
    H, W = images.shape[-2:]
    grid = clip.image_grid(images.to(next(clip.model.parameters()).device))
    text = clip.text([query]).expand(images.shape[0], -1)
    return LanguageInputs(grid, K, camera_from_world, H, W, text)
