"""mVNeRF: the visual embedding, a coarse and a fine field, hierarchical volume rendering."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from shared.config.nerf import NerfConfig
from shared.nerf.field import FieldActivations, FieldOutput, MultiViewField, SourceViews
from shared.nerf.renderer import RenderResult, volume_render
from shared.nerf.sampler import importance_samples, stratified_samples
from shared.nerf.visual_embedding import VisualEmbedding


@dataclass
class RayOutputs:
    coarse: RenderResult
    fine: RenderResult


class MVNeRF(nn.Module):
    def __init__(self, cfg: NerfConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = VisualEmbedding(cfg.encoder)
        self.coarse = MultiViewField(cfg.field, cfg.encoder.feature_channels)
        self.fine = MultiViewField(cfg.field, cfg.encoder.feature_channels)

    def encode(self, images: torch.Tensor, K: torch.Tensor, camera_from_world: torch.Tensor) -> SourceViews:
        """Source views (B, V, 3, H, W) in [0, 1] with their cameras -> conditioning for the fields.

        The image features are computed once here and reused by every ray and query.
        """
        B, V = images.shape[:2]
        features = self.encoder(images.flatten(0, 1))
        return SourceViews(features.unflatten(0, (B, V)), images, K, camera_from_world)

    def query(self, sources: SourceViews, points: torch.Tensor, dirs: torch.Tensor, fine: bool = True) -> FieldOutput:
        """The field at world points/directions (B, N, 3), activations included (for the grasp model)."""
        return (self.fine if fine else self.coarse)(points, dirs, sources)

    def query_activations(
        self, sources: SourceViews, points: torch.Tensor, dirs: torch.Tensor, fine: bool = True
    ) -> FieldActivations:
        """`query(...).activations` without running the density and colour heads (the grasp model's path)."""
        return (self.fine if fine else self.coarse).activations(points, dirs, sources)

    def render_rays(
        self,
        sources: SourceViews,
        origins: torch.Tensor,
        dirs: torch.Tensor,
        perturb: bool,
        generator: torch.Generator | None = None,
    ) -> RayOutputs:
        """Coarse and fine renderings of rays (B, R, 3) whose parameter t is camera depth."""
        s = self.cfg.sampling
        B, R = origins.shape[:2]
        scale = dirs.norm(dim=-1)
        t_c = stratified_samples(s.near, s.far, s.coarse, (B, R), perturb, generator, origins.device)
        coarse = self._render(self.coarse, sources, origins, dirs, t_c, scale)
        t_f = importance_samples(t_c, coarse.weights, s.fine, perturb, generator) if s.fine else t_c
        fine = self._render(self.fine, sources, origins, dirs, t_f, scale)
        return RayOutputs(coarse, fine)

    @staticmethod
    def _render(field: MultiViewField, sources: SourceViews, origins, dirs, t, scale) -> RenderResult:
        B, R, S = t.shape
        points = origins[:, :, None] + t[..., None] * dirs[:, :, None]
        out = field(points.reshape(B, R * S, 3), dirs[:, :, None].expand(B, R, S, 3).reshape(B, R * S, 3), sources)
        return volume_render(out.density.reshape(B, R, S), out.rgb.reshape(B, R, S, 3), t, scale)
