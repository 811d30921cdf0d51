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

Candidate pruning (beyond the thesis; `PolicyConfig.prune_every`, off by default): the steps run
in segments of `prune_every`; between segments only the best `prune_keep` of the candidates go on
(at least `prune_min`), ranked by the value each had at its last gradient evaluation (free: the
step computed it). Survivors keep their Adam moments and the schedule continues, so without
pruning the segments are one and the result is the thesis's, bit for bit.
"""

from __future__ import annotations

import math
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


def _pose_gradients(value_fn: ValueFn, pos: torch.Tensor, quat: torch.Tensor):
    """(d value / d position, d value / d quaternion, value) at the candidates."""
    value = value_fn(pos, quat)
    if value.shape != pos.shape[:1]:
        raise ValueError(f"value_fn must return shape ({pos.shape[0]},), got {tuple(value.shape)}")
    if not value.requires_grad:
        raise ValueError("value_fn's output does not depend differentiably on the pose")
    g_pos, g_quat = torch.autograd.grad(value.sum(), [pos, quat], allow_unused=True)
    g_pos = torch.zeros_like(pos) if g_pos is None else g_pos
    g_quat = torch.zeros_like(quat) if g_quat is None else g_quat
    # a model that is garbage where a candidate stands (e.g. a backbone under heavy DP noise) gives it a
    # non-finite value or gradient: that candidate stays where it is and ranks last, instead of turning
    # its pose into NaN (whose projection the hand-written backward's grid sampler reads out of bounds:
    # a segfault). Finite values and gradients pass unchanged
    if not (torch.isfinite(g_pos).all() and torch.isfinite(g_quat).all() and torch.isfinite(value).all()):
        g_pos, g_quat = (torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0) for g in (g_pos, g_quat))
        value = torch.nan_to_num(value.detach(), nan=-torch.inf, posinf=-torch.inf)
    return g_pos, g_quat, value.detach()


@dataclass
class _Ascent:
    """Candidates between segments of steps: poses, their Adam moments (None before the first
    step), the learning rates the next step uses, the values at the last gradient evaluation."""

    positions: torch.Tensor
    quaternions: torch.Tensor
    lr_t: float
    lr_r: float
    moments: tuple[dict, dict] | None = None  # Adam state of (translation, rotation)
    values: torch.Tensor | None = None

    def select(self, index) -> _Ascent:
        moments = None
        if self.moments is not None:
            moments = tuple({k: v if k == "step" else v[index] for k, v in m.items()} for m in self.moments)
        values = None if self.values is None else self.values[index]
        return _Ascent(self.positions[index], self.quaternions[index], self.lr_t, self.lr_r, moments, values)  # type: ignore[arg-type]

    @staticmethod
    def join(parts: list[_Ascent]) -> _Ascent:
        first = parts[0]
        moments = None
        if first.moments is not None:
            moments = tuple(
                {k: first.moments[i][k] if k == "step" else torch.cat([p.moments[i][k] for p in parts]) for k in m}  # type: ignore[index]
                for i, m in enumerate(first.moments)
            )
        values = None if first.values is None else torch.cat([p.values for p in parts])  # type: ignore[misc]
        pos, quat = torch.cat([p.positions for p in parts]), torch.cat([p.quaternions for p in parts])
        return _Ascent(pos, quat, first.lr_t, first.lr_r, moments, values)  # type: ignore[arg-type]


def _ascend(
    value_fn: ValueFn,
    start: _Ascent,
    steps: int,
    done: int,
    box: Workspace,
    cfg: PolicyConfig,
    batch: int,
    on_step: Callable[[PolicyStep], None] | None,
) -> _Ascent:
    """`steps` more steps (after `done`) of one batch of candidates."""
    pos = start.positions.clone().requires_grad_(True)
    quat = start.quaternions.clone().requires_grad_(True)
    opt_t = torch.optim.Adam([pos], lr=start.lr_t, maximize=True)
    opt_r = torch.optim.Adam([quat], lr=start.lr_r, maximize=True)
    if start.moments is not None:  # go on from the previous segment
        for opt, param, saved in ((opt_t, pos, start.moments[0]), (opt_r, quat, start.moments[1])):
            opt.state[param] = {k: v.clone() for k, v in saved.items()}
    sched_t = torch.optim.lr_scheduler.ExponentialLR(opt_t, gamma=cfg.decay_t)
    sched_r = torch.optim.lr_scheduler.ExponentialLR(opt_r, gamma=cfg.decay_r)
    value = start.values
    for k in range(done, done + steps):
        pos.grad, quat.grad, value = _pose_gradients(value_fn, pos, quat)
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
    moments = (dict(opt_t.state[pos]), dict(opt_r.state[quat])) if steps else start.moments
    return _Ascent(
        pos.detach(), quat.detach(), opt_t.param_groups[0]["lr"], opt_r.param_groups[0]["lr"], moments, value
    )


def segments(cfg: PolicyConfig) -> list[int]:
    """The steps of each segment: one segment of all steps unless the policy prunes."""
    every = cfg.prune_every
    if every <= 0 or every >= cfg.steps:
        return [cfg.steps]
    full, rest = divmod(cfg.steps, every)
    return [every] * full + ([rest] if rest else [])


def survivors(values: torch.Tensor, cfg: PolicyConfig) -> torch.Tensor:
    """Indices of the candidates that go on after a segment: the best prune_keep (at least prune_min)."""
    n = values.shape[0]
    keep = min(n, max(cfg.prune_min, math.ceil(cfg.prune_keep * n)))
    return torch.sort(values, descending=True, stable=True).indices[:keep]


def optimise(
    value_fn: ValueFn,
    box: Workspace,
    cfg: PolicyConfig = PolicyConfig(),
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    on_step: Callable[[PolicyStep], None] | None = None,
    initial: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> RankedGrasps:
    """Run the implicit policy on `value_fn` and return the candidates ranked by final value (all of
    them; with pruning, the survivors of the last segment).

    `initial` (positions (L, 3), quaternions (L, 4)) replaces the uniform draw of the candidates (a
    diagnostic: the ascent from known good grasps); `cfg.candidates` is then not used.

    Candidates are drawn with `generator` (torch's global RNG when None) on the generator's
    device and then moved to `device` (default: CPU), so a seed gives the same result for any
    batch size. Only the pose receives gradients (`torch.autograd.grad`); parameters inside
    `value_fn` are left alone."""
    device = torch.device("cpu") if device is None else torch.device(device)
    sample_device = generator.device if generator is not None else "cpu"
    if initial is None:
        pos0, quat0 = uniform_poses(cfg.candidates, box, generator, device=sample_device)
    else:
        pos0, quat0 = initial[0].float(), initial[1].float() / initial[1].float().norm(dim=-1, keepdim=True)
    state, done = _Ascent(pos0.to(device), quat0.to(device), cfg.lr_t, cfg.lr_r), 0
    plan = segments(cfg)
    for i, steps in enumerate(plan):
        if i > 0:
            assert state.values is not None
            state = state.select(survivors(state.values, cfg))
        parts = []
        for b, start in enumerate(range(0, state.positions.shape[0], cfg.batch)):
            with torch.enable_grad():
                parts.append(
                    _ascend(value_fn, state.select(slice(start, start + cfg.batch)), steps, done, box, cfg, b, on_step)
                )
        state, done = _Ascent.join(parts), done + steps
    pos, quat = state.positions, state.quaternions
    with torch.no_grad():
        value = torch.cat(
            [value_fn(pos[s : s + cfg.batch], quat[s : s + cfg.batch]).detach() for s in range(0, len(pos), cfg.batch)]
        )
    quat = torch.where(quat[:, 3:] < 0, -quat, quat)
    value = torch.nan_to_num(value, nan=-torch.inf, posinf=-torch.inf)  # garbage ranks last (`_pose_gradients`)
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
