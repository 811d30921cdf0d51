"""The grasp value model Q(o, a) (thesis eq. 3.19): SPD -> backbone embeddings -> readout.

A grasp model file is self-contained: one safetensors file with the backbone's weights under
`backbone.` and the readout's under `readout.`, and a JSON sidecar with both configurations,
the support-pose geometry, the variant and the number of source views.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from shared.base.errors import UserError
from shared.config.nerf import NerfConfig
from shared.engine.checkpoint import load_checkpoint, save_checkpoint
from shared.engine.compilation import compiled
from shared.grasp.clip_readout import ClipGraspValueReadout, ClipReadoutConfig
from shared.grasp.embedding import support_embeddings
from shared.grasp.language import LanguageInputs, tcp_image_vectors
from shared.grasp.readout import GraspValueReadout, ReadoutConfig
from shared.grasp.spd import SupportPoseGeometry
from shared.grasp.value_gradient import PoseValue, supports
from shared.nerf.activations import FROM_OUTPUTS, activations_of
from shared.nerf.field import SourceViews
from shared.nerf.model import MVNeRF

KIND = "grasp-value-model"


class GraspValueModel(nn.Module):
    def __init__(
        self,
        backbone: MVNeRF,
        readout: GraspValueReadout | ClipGraspValueReadout,
        geometry: SupportPoseGeometry,
        views: int,
        variant: str,
    ):
        super().__init__()
        self.backbone, self.readout, self.geometry = backbone, readout, geometry
        self.views, self.variant = views, variant

    @staticmethod
    def create(
        backbone: MVNeRF,
        views: int,
        variant: str,
        geometry: SupportPoseGeometry | None = None,
        readout_cfg: ReadoutConfig | None = None,
        clip_dim: int = 512,
    ) -> GraspValueModel:
        """A new model; the `clip` variant's readout is the CLIP readout for CLIP vectors of `clip_dim`."""
        from shared.geometry.gripper import GripperConfig

        geometry = geometry or SupportPoseGeometry.for_gripper(GripperConfig())
        width = backbone.cfg.field.width
        readout: GraspValueReadout | ClipGraspValueReadout
        if variant == "clip":
            readout = ClipGraspValueReadout(ClipReadoutConfig(readout_cfg or ReadoutConfig(), clip_dim=clip_dim), width)
        else:
            readout = GraspValueReadout(readout_cfg or ReadoutConfig(), width)
        return GraspValueModel(backbone, readout, geometry, views, variant)

    @property
    def frozen_backbone(self) -> bool:
        return self.variant != "base"

    def freeze_backbone(self) -> None:
        """Frozen variants: no gradients into the backbone, and normalisation uses its stored statistics."""
        self.backbone.eval()
        for p in self.backbone.parameters():
            p.requires_grad_(False)

    def encode(self, images: torch.Tensor, K: torch.Tensor, camera_from_world: torch.Tensor) -> SourceViews:
        """Image features of (B, V) calibrated views: computed once, reused for every candidate."""
        return self.backbone.encode(images, K, camera_from_world)

    def embeddings(
        self, sources: SourceViews, position: torch.Tensor, quaternion: torch.Tensor, chunk: int | None = None
    ) -> torch.Tensor:
        return support_embeddings(self.backbone, sources, position, quaternion, self.geometry, chunk=chunk)

    def values(
        self,
        sources: SourceViews,
        position: torch.Tensor,
        quaternion: torch.Tensor,
        chunk: int | None = None,
        language: LanguageInputs | None = None,
    ) -> torch.Tensor:
        """Q for (B, N) candidate poses -> (B, N); the clip variant needs the prompt's `language` inputs."""
        emb = self.embeddings(sources, position, quaternion, chunk)
        if self.variant != "clip":
            return self.readout(emb)
        if language is None:
            raise ValueError("the clip variant's values need a prompt (LanguageInputs)")
        return self.readout(emb, tcp_image_vectors(language, position), language.text[:, None, :])

    def sidecar(self) -> dict[str, Any]:
        return {
            "kind": KIND,
            "variant": self.variant,
            "views": self.views,
            "nerf": self.backbone.cfg.to_dict(),
            "readout": asdict(self.readout.cfg),
            "geometry": asdict(self.geometry),
        }


def save_grasp_model(stem: Path, model: GraspValueModel, extra: dict[str, Any]) -> Path:
    tensors = {
        **{f"backbone.{k}": v for k, v in model.backbone.state_dict().items()},
        **{f"readout.{k}": v for k, v in model.readout.state_dict().items()},
    }
    return save_checkpoint(stem, tensors, {**extra, **model.sidecar()})


def load_grasp_model(path: Path, device: torch.device | str = "cpu") -> tuple[GraspValueModel, dict[str, Any]]:
    """The grasp model a file describes, weights loaded exactly; UserError if it is not one."""
    tensors, sidecar = load_checkpoint(path)
    if sidecar.get("kind") != KIND:
        raise UserError(
            f"{path} is not a grasp model (kind {sidecar.get('kind')!r}); train one with `fedgrasp train-grasp`"
        )
    try:
        backbone = MVNeRF(NerfConfig.from_dict(sidecar["nerf"]))
        backbone.load_state_dict({k[9:]: v for k, v in tensors.items() if k.startswith("backbone.")}, strict=True)
        geometry = SupportPoseGeometry(**sidecar["geometry"])
        readout = readout_from_sidecar(sidecar, backbone.cfg.field.width)
        readout.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("readout.")}, strict=True)
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise UserError(
            f"{path}: weights do not match the configuration in its sidecar ({str(e).splitlines()[0]})"
        ) from None
    model = GraspValueModel(backbone, readout, geometry, int(sidecar["views"]), str(sidecar["variant"]))
    model.freeze_backbone()
    model.readout.eval()
    return model.to(device), sidecar


def readout_from_sidecar(sidecar: dict[str, Any], width: int) -> GraspValueReadout | ClipGraspValueReadout:
    if sidecar.get("variant") == "clip":
        spec = dict(sidecar["readout"])
        return ClipGraspValueReadout(ClipReadoutConfig(readout=ReadoutConfig(**spec.pop("readout")), **spec), width)
    return GraspValueReadout(ReadoutConfig(**sidecar["readout"]), width)


def observation_value_fn(
    model: GraspValueModel,
    images: torch.Tensor,
    K: torch.Tensor,
    camera_from_world: torch.Tensor,
    chunk: int | None = None,
    language: LanguageInputs | None = None,
    compile: bool = False,
    by_hand: bool = True,
):
    """Q(o, ·) for one observation of V calibrated views (V, 3, H, W): value_fn(pos (n,3), quat (n,4)) -> (n,).

    The image features are computed here, once. A 1-view model given several views sums its
    per-view values (thesis eq. 3.28); a 3-view model needs exactly three views. The clip variant
    needs the prompt's `language` inputs, one row per view (shared.grasp.language.observation_language).

    compile: the value (and so its backward, the pose gradients) runs under torch.compile
    (`shared.engine.compilation`), one compiled function per process for every model and observation;
    while it runs, the model's nonlinearities are `shared.nerf.activations.FROM_OUTPUTS` (equal
    values; gradients equal to rounding), and the model's own are back when it returns.
    """
    V = images.shape[0]
    if model.views not in (1, V):
        raise UserError(f"this {model.views}-view grasp model needs {model.views} views, got {V}")
    # oneDNN's convolutions block their work by the thread count, so their features (and every plan
    # after them) would round differently on 1 and 2 threads; ATen's own are the same bits on any
    # count, which `--workers` relies on (tests/test_workers.py). It costs ~25 ms per observation at small.
    with _without_onednn():
        if model.views == 1:
            sources = model.encode(images[:, None], K[:, None], camera_from_world[:, None])  # V one-view observations
        else:
            sources = model.encode(images[None], K[None], camera_from_world[None])
    if by_hand and not compile and language is None and supports(model):
        return PoseValue(model, sources)

    def value_fn(position: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
        if not compile:
            return summed_values(model, sources, position, quaternion, chunk, language)
        with activations_of(model, FROM_OUTPUTS):  # only while the compiled value runs
            return _compiled_summed_values()(model, sources, position, quaternion, chunk, language)

    return value_fn


@contextlib.contextmanager
def _without_onednn() -> Iterator[None]:
    """ATen's own CPU kernels for the block (not `torch.backends.mkldnn.flags`: it also sets TF32, with a warning)."""
    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False  # type: ignore[assignment]
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


def summed_values(
    model: GraspValueModel,
    sources: SourceViews,
    position: torch.Tensor,
    quaternion: torch.Tensor,
    chunk: int | None,
    language: LanguageInputs | None,
) -> torch.Tensor:
    """Q of candidates (n, 3) / (n, 4) summed over the batch of `sources` (the views of a 1-view model) -> (n,)."""
    batch = sources.images.shape[0]
    values = model.values(
        sources, position[None].expand(batch, -1, -1), quaternion[None].expand(batch, -1, -1), chunk, language
    )
    return values.sum(0)


@functools.cache
def _compiled_summed_values():
    return compiled(summed_values, "the grasp value")
