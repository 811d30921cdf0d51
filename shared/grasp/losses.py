"""The grasp value model's losses: pose loss (thesis eq. 3.23) and trajectory loss (eq. 4.2-4.4).

Conventions: a pose is a position (..., 3) and a quaternion (..., 4) in (x, y, z, w) order; a
trajectory row is the 7 numbers (x, y, z, qx, qy, qz, qw). Gradients and steps are in the same
7-D coordinates, translation and rotation parts treated separately.

Pose loss: column 0 of `values` is the demonstrated grasp, the other K columns negatives. The
KL divergence from the one-hot label p to softmax(values) equals the cross entropy -log r_0
(p's entropy is 0), averaged over the batch.

Negatives (thesis 3.3: 191 per positive, 24 of them near it): near ones are the demonstration
perturbed by Gaussian noise of 2 cm per axis and a rotation by a Gaussian rotation vector of
15 deg per axis (`shared.grasp.poses.perturbed_poses`), positions clamped into the workspace;
the rest are uniform in the workspace box with uniformly random rotations.

Trajectory loss: for a window of consecutive demonstration poses a_t -> a_{t+1}, perturbed poses
a_r near a_t are supervised so that grad_a Q(a_r) points along a_{t+1} - a_r: the translation
difference and the naive linear quaternion difference (a_{t+1}'s quaternion first flipped into
a_r's hemisphere, so that q and -q, the same rotation, give the same target). Per pose pair
(a_t, a_{t+1}) the loss is the thesis's eq. 4.3: the sum over the perturbed poses a_r of
-(cos_t + cos_r), in [-2n, 2n] for n perturbations; pairs and batch elements are averaged, as
the pose loss averages its batch. (A mean over the perturbations instead divides the term by n,
which only rescales its weight against the pose loss; the thesis's sum is kept.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from shared.geometry.workspace import Workspace
from shared.grasp.poses import clamp_to_box, perturbed_poses, uniform_poses

NEAR_TRANSLATION = 0.02  # m, std per axis
NEAR_ROTATION = math.radians(15.0)  # rad, std per rotation-vector axis


def pose_negatives(
    position: torch.Tensor,
    quaternion: torch.Tensor,
    box: Workspace = Workspace(),
    total: int = 191,
    near: int = 24,
    near_translation: float = NEAR_TRANSLATION,
    near_rotation: float = NEAR_ROTATION,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Negatives (B, total, 3) / (B, total, 4) for demonstrations (B, 3) / (B, 4).

    Columns [0, near) are near the demonstration, [near, total) uniform in the workspace.
    """
    if not 0 <= near <= total:
        raise ValueError(f"need 0 <= near <= total, got near={near}, total={total}")
    B = position.shape[0]
    near_p, near_q = perturbed_poses(position, quaternion, near, near_translation, near_rotation, generator)
    near_p = clamp_to_box(near_p, box)
    far_p, far_q = uniform_poses(B * (total - near), box, generator, dtype=position.dtype, device=position.device)
    far_p, far_q = far_p.reshape(B, total - near, 3), far_q.reshape(B, total - near, 4)
    return torch.cat([near_p, far_p], 1), torch.cat([near_q, far_q], 1)


def pose_loss(values: torch.Tensor) -> torch.Tensor:
    """KL(one-hot || softmax(values)) = -log softmax(values)[:, 0], mean over the batch; values (B, 1 + K)."""
    return -values.log_softmax(dim=-1)[..., 0].mean()


@dataclass
class TrajectorySamples:
    """Perturbed poses a_r (..., n, 3) / (..., n, 4) and their targets a_{t+1} - a_r (same shapes)."""

    position: torch.Tensor
    quaternion: torch.Tensor
    step_position: torch.Tensor
    step_quaternion: torch.Tensor


def trajectory_samples(
    current: torch.Tensor,
    next_poses: torch.Tensor,
    n: int = 32,
    translation: float = NEAR_TRANSLATION,
    rotation: float = NEAR_ROTATION,
    generator: torch.Generator | None = None,
) -> TrajectorySamples:
    """n poses a_r near each current pose a_t (..., 7), and the steps a_{t+1} - a_r towards the next pose.

    The perturbation is the near-negative one (Gaussian, `translation` m and `rotation` rad std).
    """
    pos, quat = perturbed_poses(current[..., :3], current[..., 3:], n, translation, rotation, generator)
    next_pos, next_quat = next_poses[..., None, :3], next_poses[..., None, 3:]
    next_quat = next_quat / next_quat.norm(dim=-1, keepdim=True)
    sign = torch.where((next_quat * quat).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(quat.dtype)
    return TrajectorySamples(pos, quat, next_pos - pos, sign * next_quat - quat)


def trajectory_loss(
    grad_position: torch.Tensor,
    grad_quaternion: torch.Tensor,
    step_position: torch.Tensor,
    step_quaternion: torch.Tensor,
    eps: float = 1e-12,
) -> torch.Tensor:
    """-(cos(grad_t, step_t) + cos(grad_r, step_r)) per sample, inputs (..., n, 3) and (..., n, 4) with
    the n perturbed poses of a pose pair on the second-last axis: summed over the n (eq. 4.3),
    averaged over everything before them."""
    cos_t = F.cosine_similarity(grad_position, step_position, dim=-1, eps=eps)
    cos_r = F.cosine_similarity(grad_quaternion, step_quaternion, dim=-1, eps=eps)
    return -(cos_t + cos_r).sum(-1).mean()
