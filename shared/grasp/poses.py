"""TCP poses as torch tensors: a position (..., 3) and a unit quaternion (..., 4), (x, y, z, w).

The same conventions as `shared.geometry.transforms` (numpy), in torch so that gradients flow
to the pose. A pose maps gripper-frame points into the world frame; the workspace is the box
`shared.geometry.workspace.Workspace`.
"""

from __future__ import annotations

import torch

from shared.geometry.workspace import Workspace


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4); q is normalised first."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b (rotation b first, then a)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def axis_angle_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4) of rotation vectors (..., 3) (axis times angle in radians)."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    half = angle / 2
    scale = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-8), 0.5 - angle**2 / 48)
    return torch.cat([rotvec * scale, torch.cos(half)], -1)


def random_quaternions(
    n: int, generator: torch.Generator | None = None, dtype=torch.float32, device="cpu"
) -> torch.Tensor:
    """n quaternions uniform on SO(3) (normalised 4-D Gaussians), w >= 0."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype, device=device)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[:, 3:] < 0, -q, q)


def uniform_poses(
    n: int, box: Workspace, generator: torch.Generator | None = None, dtype=torch.float32, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """n poses with positions uniform in the workspace box and uniformly random rotations."""
    lo, hi = torch.tensor(box.lower, dtype=dtype, device=device), torch.tensor(box.upper, dtype=dtype, device=device)
    u = torch.rand(n, 3, generator=generator, dtype=dtype, device=device)
    return lo + u * (hi - lo), random_quaternions(n, generator, dtype, device)


def perturbed_poses(
    position: torch.Tensor,
    quaternion: torch.Tensor,
    n: int,
    translation: float,
    rotation: float,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """n poses near each given pose (..., 3) / (..., 4): Gaussian position noise with std `translation`
    metres, and a rotation about a random axis by a Gaussian angle with std `rotation` radians.
    Returns (..., n, 3) and (..., n, 4)."""
    shape = position.shape[:-1] + (n,)
    dp = torch.randn(*shape, 3, generator=generator, dtype=position.dtype, device=position.device) * translation
    rv = torch.randn(*shape, 3, generator=generator, dtype=position.dtype, device=position.device) * rotation
    q = quat_multiply(axis_angle_to_quat(rv), quaternion.unsqueeze(-2).expand(*shape, 4))
    return position.unsqueeze(-2) + dp, q / q.norm(dim=-1, keepdim=True)


def clamp_to_box(position: torch.Tensor, box: Workspace) -> torch.Tensor:
    lo, hi = box.tensors(position)
    return torch.maximum(torch.minimum(position, hi), lo)
