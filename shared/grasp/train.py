"""One optimisation step of the grasp value model: pose loss, and for dGrasp the trajectory loss.

Per batch element: the camera measurements of one scene and one demonstration of that scene.
The pose loss scores the demonstrated grasp against negatives (thesis eq. 3.23). The trajectory
loss aligns ∇ₐQ at poses near a window of the demonstration's trajectory with the step to the
next demonstrated pose (thesis eq. 4.3); `GraspTrainConfig.pose_gradient` picks how ∇ₐQ is
formed (both exact; see shared/grasp/gradients.py).
"""

from __future__ import annotations

import time

import torch

from shared.config.grasp import GraspTrainConfig
from shared.geometry.workspace import Workspace
from shared.grasp.embedding import NUM_ACTIVATIONS
from shared.grasp.gradients import (
    embedding_jacobian,
    naive_value_and_pose_gradient,
    value_and_pose_gradient,
)
from shared.grasp.language import FusedReadout, LanguageInputs, fused, tcp_image_vectors
from shared.grasp.losses import (
    pose_loss,
    pose_negatives,
    trajectory_loss,
    trajectory_samples,
)
from shared.grasp.model import GraspValueModel


def make_optimizer(model: GraspValueModel, cfg: GraspTrainConfig) -> torch.optim.Adam:
    """Adam: the readout always trains; the base variant also trains the backbone (ViT at its own rate)."""
    groups = [{"params": list(model.readout.parameters()), "lr": cfg.lr_readout}]
    if not model.frozen_backbone:
        vit = set(id(p) for p in model.backbone.encoder.vit.parameters())
        groups += [
            {"params": [p for p in model.backbone.parameters() if id(p) not in vit], "lr": cfg.lr_field},
            {"params": list(model.backbone.encoder.vit.parameters()), "lr": cfg.lr_encoder},
        ]
    return torch.optim.Adam(groups)


def grasp_losses(
    model: GraspValueModel,
    batch: dict[str, torch.Tensor],
    cfg: GraspTrainConfig,
    generator: torch.Generator,
    box: Workspace = Workspace(),
) -> dict[str, torch.Tensor]:
    """The losses of one batch (tensors on the model's device); `loss` is what to minimise."""
    with torch.set_grad_enabled(torch.is_grad_enabled() and not model.frozen_backbone):
        sources = model.encode(batch["images"], batch["K"], batch["camera_from_world"])
    language = batch_language(batch) if model.variant == "clip" else None
    grasp = batch["grasp"]
    pos, quat = grasp[:, :3], grasp[:, 3:]
    neg_pos, neg_quat = pose_negatives(pos, quat, box, cfg.negatives, cfg.near_negatives, generator=generator)
    cand_pos, cand_quat = [pos[:, None], neg_pos], [quat[:, None], neg_quat]
    others = language is not None and "others" in batch
    if others:  # the prompt's object is the positive; the other objects' grasps are negatives
        cand_pos.append(batch["others"][..., :3])
        cand_quat.append(batch["others"][..., 3:])
    values = model.values(sources, torch.cat(cand_pos, 1), torch.cat(cand_quat, 1), language=language)
    if others:
        hidden = torch.cat(
            [torch.ones_like(values[:, : -batch["others"].shape[1]], dtype=torch.bool), batch["others_mask"]], 1
        )
        values = values.masked_fill(~hidden, float("-inf"))
    out = {"pose_loss": pose_loss(values)}
    out["positive_probability"] = torch.softmax(values.detach(), 1)[:, 0].mean()
    loss = out["pose_loss"]
    if model.variant in ("dgrasp", "clip"):
        window, following = batch["window"], batch["window_next"]
        near = trajectory_samples(window, following, cfg.perturbations, generator=generator)  # (B, 6, n, ...)
        B = window.shape[0]
        embed, readout = pose_functions(model, sources, language)
        pos_r, quat_r = near.position.reshape(B, -1, 3), near.quaternion.reshape(B, -1, 4)
        if cfg.pose_gradient == "jacobian":
            _, grad_pos, grad_quat = value_and_pose_gradient(readout, *embedding_jacobian(embed, pos_r, quat_r))
        else:
            _, grad_pos, grad_quat = naive_value_and_pose_gradient(readout, embed, pos_r, quat_r)
        out["trajectory_loss"] = trajectory_loss(
            grad_pos.reshape(near.step_position.shape),
            grad_quat.reshape(near.step_quaternion.shape),
            near.step_position,
            near.step_quaternion,
        )
        loss = loss + cfg.trajectory_weight * out["trajectory_loss"]
    out["loss"] = loss
    return out


def batch_language(batch: dict[str, torch.Tensor]) -> LanguageInputs:
    """The clip variant's inputs from a batch (shared.grasp.data: the 1 source view's grid and calibration)."""
    H, W = batch["images"].shape[-2:]
    return LanguageInputs(batch["clip_grid"], batch["K"][:, 0], batch["camera_from_world"][:, 0], H, W, batch["text"])


def pose_functions(model: GraspValueModel, sources, language: LanguageInputs | None):
    """(embed_fn(position, quaternion), readout) for grad_a Q: the support-pose embeddings and the
    readout, or for the clip variant [embeddings, TCP image vector] and the readout that splits them."""
    if language is None:
        return (lambda p, q: model.embeddings(sources, p, q)), model.readout
    shape = (model.geometry.num_poses, NUM_ACTIVATIONS, model.backbone.cfg.field.width)

    def embed(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return fused(model.embeddings(sources, p, q), tcp_image_vectors(language, p))

    return embed, FusedReadout(model.readout, language.text, shape)


def training_step(
    model: GraspValueModel,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    cfg: GraspTrainConfig,
    generator: torch.Generator,
    device: torch.device,
) -> dict[str, float]:
    t0 = time.perf_counter()
    batch = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    model.readout.train()
    if not model.frozen_backbone:
        model.backbone.train()
    losses = grasp_losses(model, batch, cfg, generator)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward(inputs=[p for p in model.parameters() if p.requires_grad])  # weights only, not the poses
    optimizer.step()
    stats = {k: float(v.detach()) for k, v in losses.items()}
    stats["compute_seconds"] = time.perf_counter() - t0
    return stats
