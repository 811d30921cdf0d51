"""The implicit grasp policy: gradient ascent on a differentiable grasp value (thesis 3.2.4).

L candidate TCP poses (position (3,) and unit quaternion (x, y, z, w)) are drawn uniformly in
the workspace (Algorithm 1, line 1) and each is refined independently by gradient *ascent* on
the value Q(o, a) (eq. 3.25). As in the thesis, two Adam optimisers are used, one for the
translation and one for the rotation parameters, each with its own initial learning rate and
an exponential decay per step: the k-th step (k = 0, 1, ...) uses lr0 * decay**k. The
quaternion step is taken element-wise in R^4; after every step the quaternion is renormalised
to unit length and the position is clamped into the workspace ("NormalizePose", line 5).
After a fixed number of steps the candidates are ranked by their final value (line 8).

Defaults are the thesis's (3.3.3): 8000 candidates, 32 steps, lr_t 0.01 decaying by 0.93,
lr_r 0.98 decaying by 0.95. Candidates are processed in memory-bounded batches; Adam and the
schedule act element-wise, so the batch size does not change the result.

1-view models are run on three views by summing the per-view values (eq. 3.28): `fuse_views`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from shared.config.policy import PolicyConfig
from shared.geometry.workspace import Workspace
from shared.grasp.poses import clamp_to_box, uniform_poses

ValueFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""value_fn(positions (n, 3), quaternions (n, 4)) -> values (n,), differentiable in both."""


@dataclass(frozen=True)
class RankedGrasps:
    """Grasp poses sorted by value, best first: positions (L, 3), quaternions (L, 4) with w >= 0,
    values (L,)."""

    positions: torch.Tensor
    quaternions: torch.Tensor
    values: torch.Tensor

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def top(self, k: int) -> RankedGrasps:
        """The k best grasps (all of them when k exceeds their number)."""
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        return RankedGrasps(self.positions[:k], self.quaternions[:k], self.values[:k])


@dataclass(frozen=True)
class PolicyStep:
    """State handed to `optimise`'s `on_step` after each step of one batch (read-only views).

    `step` counts the steps done (1..cfg.steps); `lr_t` / `lr_r` are the optimisers' learning
    rates now, i.e. the ones the next step would use: lr0 * decay**step."""

    batch: int
    step: int
    positions: torch.Tensor
    quaternions: torch.Tensor
    lr_t: float
    lr_r: float


def _pose_gradients(value_fn: ValueFn, pos: torch.Tensor, quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    value = value_fn(pos, quat)
    if value.shape != pos.shape[:1]:
        raise ValueError(f"value_fn must return shape ({pos.shape[0]},), got {tuple(value.shape)}")
    if not value.requires_grad:
        raise ValueError("value_fn's output does not depend differentiably on the pose")
    g_pos, g_quat = torch.autograd.grad(value.sum(), [pos, quat], allow_unused=True)
    return (torch.zeros_like(pos) if g_pos is None else g_pos), (torch.zeros_like(quat) if g_quat is None else g_quat)


def _ascend(
    value_fn: ValueFn,
    pos0: torch.Tensor,
    quat0: torch.Tensor,
    box: Workspace,
    cfg: PolicyConfig,
    batch: int,
    on_step: Callable[[PolicyStep], None] | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    pos = pos0.clone().requires_grad_(True)
    quat = quat0.clone().requires_grad_(True)
    opt_t = torch.optim.Adam([pos], lr=cfg.lr_t, maximize=True)
    opt_r = torch.optim.Adam([quat], lr=cfg.lr_r, maximize=True)
    sched_t = torch.optim.lr_scheduler.ExponentialLR(opt_t, gamma=cfg.decay_t)
    sched_r = torch.optim.lr_scheduler.ExponentialLR(opt_r, gamma=cfg.decay_r)
    for k in range(cfg.steps):
        pos.grad, quat.grad = _pose_gradients(value_fn, pos, quat)
        opt_t.step()
        opt_r.step()
        sched_t.step()
        sched_r.step()
        with torch.no_grad():
            quat.div_(quat.norm(dim=-1, keepdim=True).clamp_min(1e-12))
            pos.copy_(clamp_to_box(pos, box))
        if on_step is not None:
            on_step(
                PolicyStep(
                    batch, k + 1, pos.detach(), quat.detach(), opt_t.param_groups[0]["lr"], opt_r.param_groups[0]["lr"]
                )
            )
    return pos.detach(), quat.detach()


def optimise(
    value_fn: ValueFn,
    box: Workspace,
    cfg: PolicyConfig = PolicyConfig(),
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    on_step: Callable[[PolicyStep], None] | None = None,
) -> RankedGrasps:
    """Run the implicit policy on `value_fn` and return all candidates ranked by final value.

    Candidates are drawn with `generator` (torch's global RNG when None) on the generator's
    device and then moved to `device` (default: CPU), so a seed gives the same result for any
    batch size. Only the pose receives gradients (`torch.autograd.grad`); parameters inside
    `value_fn` are left alone."""
    device = torch.device("cpu") if device is None else torch.device(device)
    sample_device = generator.device if generator is not None else "cpu"
    pos0, quat0 = uniform_poses(cfg.candidates, box, generator, device=sample_device)
    pos0, quat0 = pos0.to(device), quat0.to(device)
    positions, quaternions, values = [], [], []
    for b, start in enumerate(range(0, cfg.candidates, cfg.batch)):
        with torch.enable_grad():
            pos, quat = _ascend(
                value_fn, pos0[start : start + cfg.batch], quat0[start : start + cfg.batch], box, cfg, b, on_step
            )
        with torch.no_grad():
            values.append(value_fn(pos, quat).detach())
        positions.append(pos)
        quaternions.append(quat)
    pos, quat, value = torch.cat(positions), torch.cat(quaternions), torch.cat(values)
    quat = torch.where(quat[:, 3:] < 0, -quat, quat)
    order = torch.sort(value, descending=True, stable=True).indices
    return RankedGrasps(pos[order], quat[order], value[order])


def fuse_views(per_view_value_fns: Sequence[ValueFn]) -> ValueFn:
    """A value function that sums the given per-view values (eq. 3.28: Q~(o, a) = sum_i Q(c_i, a))."""
    fns = list(per_view_value_fns)
    if not fns:
        raise ValueError("fuse_views needs at least one value function")

    def fused(positions: torch.Tensor, quaternions: torch.Tensor) -> torch.Tensor:
        total = fns[0](positions, quaternions)
        for fn in fns[1:]:
            total = total + fn(positions, quaternions)
        return total

    return fused
