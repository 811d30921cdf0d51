"""The conditioned field: per-view f1 on camera-frame queries, mean over views, f2, heads.

For a query point x and direction d and each source view i, the point is moved into that
camera's frame (x' = R_i x + t_i, d' = R_i d), projected into the image, and the feature grid
and the image are sampled bilinearly there. f1 runs per view; its outputs are averaged over the
views (so any number of views works and their order does not matter); f2 and the density and
colour heads follow. The activations the grasp model reads are returned with every output.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from shared.config.nerf import FieldConfig
from shared.nerf.activations import EAGER
from shared.nerf.positional_encoding import encoded_size, positional_encoding


@dataclass
class SourceViews:
    """What the field is conditioned on: V calibrated source views per batch element."""

    features: torch.Tensor  # (B, V, C, h, w) pixel-aligned feature grid
    images: torch.Tensor  # (B, V, 3, H, W) in [0, 1]
    K: torch.Tensor  # (B, V, 3, 3) intrinsics of the images
    camera_from_world: torch.Tensor  # (B, V, 4, 4)

    @property
    def num_views(self) -> int:
        return self.images.shape[1]


@dataclass
class FieldActivations:
    """Intermediate activations per query: the grasp model's embedding."""

    f1_mean: torch.Tensor  # (B, N, width) view-mean of f1's output
    f2: tuple[torch.Tensor, ...]  # each f2 block's output, (B, N, width)


@dataclass
class FieldOutput:
    density: torch.Tensor  # (B, N) >= 0
    rgb: torch.Tensor  # (B, N, 3) in [0, 1]
    activations: FieldActivations


class ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.fc0, self.fc1 = nn.Linear(width, width), nn.Linear(width, width)
        self.acts = EAGER  # shared.nerf.activations.use_activations swaps them for compilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x + fc1(relu(fc0(relu(x)))); the inner ReLU and the residual add act in place on fresh
        # Linear outputs (autograd needs neither), so each costs one pass over the rows, not two
        relu = self.acts.relu
        return self.fc1(relu(self.fc0(relu(x)), inplace=True)).add_(x)


def sample_views(sources: SourceViews, points: torch.Tensor, dirs: torch.Tensor):
    """Camera-frame points/directions (B, V, N, 3) and bilinear samples (B, V, N, C + 3) at their projections."""
    R, t = sources.camera_from_world[:, :, None, :3, :3], sources.camera_from_world[:, :, None, :3, 3]
    x = (R @ points[:, None, :, :, None]).squeeze(-1) + t
    d = (R @ dirs[:, None, :, :, None]).squeeze(-1)
    z = x[..., 2:3]
    in_front = z > 1e-4
    K = sources.K[:, :, None]
    u = K[..., 0, 0, None] * x[..., :1] / z.clamp_min(1e-4) + K[..., 0, 2, None]
    v = K[..., 1, 1, None] * x[..., 1:2] / z.clamp_min(1e-4) + K[..., 1, 2, None]
    H, W = sources.images.shape[-2:]
    grid = torch.cat([(u + 0.5) / W * 2 - 1, (v + 0.5) / H * 2 - 1], -1)  # align_corners=False convention
    B, V = grid.shape[:2]
    flat = grid.reshape(B * V, 1, -1, 2)
    feats = F.grid_sample(sources.features.flatten(0, 1), flat, align_corners=False, padding_mode="border")
    rgb = F.grid_sample(sources.images.flatten(0, 1), flat, align_corners=False, padding_mode="border")
    sampled = torch.cat([feats, rgb], 1).reshape(B, V, -1, flat.shape[2]).transpose(2, 3)
    return x, d, sampled * in_front


def split_linear(layer: nn.Linear, parts: list[torch.Tensor]) -> torch.Tensor:
    """`layer` on the concatenation of `parts` along the last axis, without building it: one matmul
    per part, each accumulated onto the previous result (equal to the concatenated form up to
    rounding). Rows flattened: (prod(leading dims), out_features)."""
    out, start = None, 0
    for part in parts:
        k = part.shape[-1]
        flat, weight = part.reshape(-1, k), layer.weight[:, start : start + k]
        out = F.linear(flat, weight, layer.bias) if out is None else torch.addmm(out, flat, weight.t())
        start += k
    assert out is not None and start == layer.in_features
    return out


class MultiViewField(nn.Module):
    def __init__(self, cfg: FieldConfig, feature_channels: int):
        super().__init__()
        self.cfg = cfg
        in_dim = (
            encoded_size(3, cfg.position_frequencies)
            + encoded_size(3, cfg.direction_frequencies)
            + feature_channels
            + 3
        )
        self.input = nn.Linear(in_dim, cfg.width)
        self.f1 = nn.ModuleList(ResBlock(cfg.width) for _ in range(cfg.f1_blocks))
        self.f2 = nn.ModuleList(ResBlock(cfg.width) for _ in range(cfg.f2_blocks))
        self.density_head = nn.Linear(cfg.width, 1)
        self.colour_head = nn.Sequential(nn.Linear(cfg.width, cfg.width // 2), nn.ReLU(), nn.Linear(cfg.width // 2, 3))

    def encodings(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """[PE(x), PE(d / |d|)] per view and query: camera-frame points and directions (B, V, N, 3)."""
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        return torch.cat(
            [
                positional_encoding(x, self.cfg.position_frequencies),
                positional_encoding(d, self.cfg.direction_frequencies),
            ],
            -1,
        )

    def forward(self, points: torch.Tensor, dirs: torch.Tensor, sources: SourceViews) -> FieldOutput:
        """points, dirs: (B, N, 3) in the world frame."""
        x, d, sampled = sample_views(sources, points, dirs)
        return self.mlp(self.encodings(x, d), sampled)

    def activations(self, points: torch.Tensor, dirs: torch.Tensor, sources: SourceViews) -> FieldActivations:
        """Only what the grasp model reads at world points/directions (B, N, 3): the density and
        colour heads are not run (equal, bit for bit, to `forward(...).activations`)."""
        x, d, sampled = sample_views(sources, points, dirs)
        return self._trunk(self.encodings(x, d), sampled)

    def _trunk(self, encoded: torch.Tensor, sampled: torch.Tensor) -> FieldActivations:
        """The layers before the heads on the per-view encodings and samples (B, V, N, .): the input
        layer meets each part with its own columns of the weight (`split_linear`: the per-view input
        of the full width is never materialised), f1 per view on flat rows, the mean over views, f2."""
        B, V, N = sampled.shape[:3]
        h = split_linear(self.input, [encoded, sampled])  # (B * V * N, width)
        for block in self.f1:
            h = block(h)
        h = h.view(B, V, N, -1).mean(dim=1).view(B * N, -1)  # over source views
        f1_mean, f2_out = h, []
        for block in self.f2:
            h = block(h)
            f2_out.append(h.view(B, N, -1))
        return FieldActivations(f1_mean.view(B, N, -1), tuple(f2_out))

    def mlp(self, encoded: torch.Tensor, sampled: torch.Tensor) -> FieldOutput:
        """The trunk and the density and colour heads on the last f2 block's output."""
        acts = self._trunk(encoded, sampled)
        last = acts.f2[-1] if acts.f2 else acts.f1_mean  # the heads read the trunk's last output
        B, N = last.shape[:2]
        h = F.relu(last.reshape(B * N, -1))
        return FieldOutput(
            density=F.softplus(self.density_head(h)).view(B, N),
            rgb=torch.sigmoid(self.colour_head(h)).view(B, N, 3),
            activations=acts,
        )
