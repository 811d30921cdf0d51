"""CLIP's frozen encoders for language-conditioned grasping (thesis 5.2.1, figure 5.6).

Image features: each source image is tiled into a 7 x 7 grid of overlapping patches, each patch
is encoded to one CLIP image embedding, and the grid is read bilinearly at the projection of the
TCP position. The thesis upsamples the grid to full resolution and reads one pixel; reading the
7 x 7 grid directly, with the patch centres as its nodes, gives the same value without the
(D x H x W) tensor. A patch is `patch_fraction` of the image's width and height, its centres a
regular grid, so neighbours overlap by half a patch at the default 1/4.

Sizes: CLIP's joint embedding space (ViT-B/32: 512-D, `projection_dim`), not the thesis's 768-D
(ViT-B/32's vision width before its projection): the element-wise product of an image and a text
vector only means something where the two were trained to align, which is the joint space.
Both vectors are L2-normalised, as CLIP compares them.

`load_clip` takes a local Hugging Face directory (a `CLIPModel` and its tokenizer, as
`save_pretrained` writes them) or a hub id (fetched into the cache when online; shared.base.pretrained).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from shared.base.errors import UserError

GRID = 7  # patches per side (thesis)
# the normalisation CLIP's image encoder was trained with (OpenAI's)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass
class Clip:
    """A frozen CLIPModel with its tokenizer; `dim` is the joint embedding's width."""

    model: torch.nn.Module
    tokenizer: object
    image_size: int
    dim: int
    source: str

    def text(self, queries: list[str]) -> torch.Tensor:
        """(N, dim) unit text embeddings of prompts (already without their articles)."""
        tokens = self.tokenizer(queries, padding=True, truncation=True, return_tensors="pt")  # type: ignore[operator]
        device = next(self.model.parameters()).device
        with torch.no_grad():
            out = self.model.get_text_features(**{k: v.to(device) for k, v in tokens.items()})  # type: ignore[operator]
        return F.normalize(_tensor(out), dim=-1)

    def image_grid(self, images: torch.Tensor, patch_fraction: float = 0.25) -> torch.Tensor:
        """(B, GRID, GRID, dim) unit embeddings of the overlapping patches of (B, 3, H, W) images in [0, 1]."""
        patches = tile(images, patch_fraction, self.image_size)  # (B * GRID * GRID, 3, s, s)
        mean = torch.tensor(CLIP_MEAN, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD, device=images.device).view(1, 3, 1, 1)
        with torch.no_grad():
            out = self.model.get_image_features(pixel_values=(patches - mean) / std)  # type: ignore[operator]
        return F.normalize(_tensor(out), dim=-1).view(images.shape[0], GRID, GRID, -1)


def _tensor(out) -> torch.Tensor:
    """transformers 5 returns the embeddings, or an output object holding them as `pooler_output`."""
    return out if isinstance(out, torch.Tensor) else out.pooler_output


def patch_centres(size: int, patch_fraction: float) -> torch.Tensor:
    """(GRID,) pixel coordinates of the patch centres along an image side of `size` pixels."""
    half = patch_fraction * size / 2
    return torch.linspace(half, size - half, GRID)


def tile(images: torch.Tensor, patch_fraction: float, out_size: int) -> torch.Tensor:
    """The GRID x GRID overlapping patches of (B, 3, H, W) images, each resized to out_size (row-major)."""
    B, _, H, W = images.shape
    ph, pw = max(1, round(patch_fraction * H)), max(1, round(patch_fraction * W))
    rows = [min(H - ph, max(0, round(c - ph / 2))) for c in patch_centres(H, patch_fraction).tolist()]
    cols = [min(W - pw, max(0, round(c - pw / 2))) for c in patch_centres(W, patch_fraction).tolist()]
    crops = [images[:, :, r : r + ph, c : c + pw] for r in rows for c in cols]
    stacked = torch.stack(crops, dim=1).flatten(0, 1)  # (B * GRID * GRID, 3, ph, pw)
    return F.interpolate(stacked, size=(out_size, out_size), mode="bilinear", align_corners=False, antialias=True)


def sample_grid(grid: torch.Tensor, uv: torch.Tensor, height: int, width: int, patch_fraction: float = 0.25):
    """Bilinear read of (B, GRID, GRID, D) patch embeddings at pixel coordinates uv (B, N, 2) of
    (height, width) images: (B, N, D). The grid's nodes are the patch centres; outside them the
    nearest border value is used."""
    cu, cv = patch_centres(width, patch_fraction), patch_centres(height, patch_fraction)
    x = (uv[..., 0] - cu[0]) / (cu[-1] - cu[0]) * 2 - 1
    y = (uv[..., 1] - cv[0]) / (cv[-1] - cv[0]) * 2 - 1
    where = torch.stack([x, y], dim=-1).unsqueeze(1).to(grid.dtype)  # (B, 1, N, 2)
    out = F.grid_sample(grid.permute(0, 3, 1, 2), where, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].permute(0, 2, 1)  # (B, N, D)


def load_clip(source: str | Path, device: torch.device | str = "cpu") -> Clip:
    """CLIPModel and tokenizer from a local directory, or a hub id (cached; fetched when online)."""
    from transformers import AutoTokenizer, CLIPModel

    from shared.base.network import offline

    name = str(source)
    local = Path(name).is_dir()
    if not local and Path(name).exists():
        raise UserError(f"--clip-model: {name} is not a directory (a CLIPModel saved with save_pretrained)")
    try:
        model = CLIPModel.from_pretrained(name, local_files_only=local or offline())
        tokenizer = AutoTokenizer.from_pretrained(name, local_files_only=local or offline())
    except (OSError, ValueError) as e:
        where = "directory" if local else "hub id (offline: only a cached one)" if offline() else "hub id"
        raise UserError(f"--clip-model: cannot load CLIP from {where} {name}: {e}".splitlines()[0]) from None
    model.eval().requires_grad_(False).to(device)
    config: Any = model.config  # transformers' config types are too loose for mypy
    return Clip(model, tokenizer, int(config.vision_config.image_size), int(config.projection_dim), name)
