"""grad_a Q for the trajectory loss and the policy, fast (J as data) and naive (create_graph).

Pose coordinates: a = (x, y, z, qx, qy, qz, qw), the 7 numbers of a position (..., 3) and a
quaternion (..., 4). grad_quat is the gradient with respect to the raw quaternion; the SPD
normalises it, so grad_quat is orthogonal to q.

By the chain rule (thesis eq. 4.6-4.7), grad_a Q = J^T dQ/dE with E = embed_fn(a) the frozen
backbone's support-pose embeddings and J = dE/da. J does not depend on the readout's weights,
so it is computed once per batch without any autograd graph and then treated as data: only
the small readout is differentiated twice (`value_and_pose_gradient`). The naive path
(`naive_value_and_pose_gradient`) backpropagates with create_graph=True through the backbone
and gives the same numbers at a much higher cost; the tests hold them equal.

J by forward-mode AD (`embedding_jacobian`): `torch.func.jvp` vmapped over the 7 basis
tangents (jacfwd's scheme: one primal pass, 7 batched tangents). Every candidate gets the same
basis tangent at once, which yields per-candidate Jacobians because embed_fn must be row-wise:
each candidate's embedding depends only on its own pose (true for `support_embeddings`).
`F.grid_sample` has no forward-mode derivative in PyTorch, so while J is computed a scoped
`TorchFunctionMode` (nothing global; active only inside the call) routes bilinear
`grid_sample` calls (zeros or border padding, 4-D input) to `bilinear_grid_sample`, the same
bilinear interpolation written with gather, floor and clamp, whose forward-mode derivative is
exact (the derivative of grid_sample itself almost everywhere; they differ only on the
measure-zero set of integer sample coordinates). `method="double_vjp"` is the alternative for
embed_fns with other ops that lack forward AD: J v = d/du <(dE/da)^T u, v>, 1 backward with
create_graph plus 7 backward passes through it.

Cost (measured on 2 CPU cores, tiny preset, 16 x 192 poses, 3 views): J needs 7 tangents
through the field, about 2x the CPU time of the naive path's forward + create_graph backward +
double backward for ONE use of J (~16 s vs ~8 s). J as data pays off when (E, J) is reused for
several readout steps, and it keeps no backbone graph alive. Let embed_fn chunk its candidates
(`support_embeddings(..., chunk=16)` ran ~1.7x faster than unchunked on CPU). PyTorch loads
its forward-AD decompositions (TorchScript) once per process on the first forward-AD call (~3 s).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import nn
from torch.overrides import TorchFunctionMode

EmbedFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
POSE_DIMS = 7
_GRID_SAMPLE_SIGNATURE = inspect.signature(F.grid_sample)


def _unnormalise(coord: torch.Tensor, size: int, align_corners: bool) -> torch.Tensor:
    if align_corners:
        return (coord + 1) / 2 * (size - 1)
    return ((coord + 1) * size - 1) / 2


def bilinear_grid_sample(
    input: torch.Tensor, grid: torch.Tensor, padding_mode: str = "zeros", align_corners: bool = False
) -> torch.Tensor:
    """`F.grid_sample(input, grid, "bilinear", padding_mode, align_corners)` for 4-D input, in gather form.

    input (N, C, H, W), grid (N, Ho, Wo, 2) with (x, y) in [-1, 1] -> (N, C, Ho, Wo). Supports
    "zeros" and "border" padding. Differentiable in both arguments in forward and reverse mode.
    """
    if padding_mode not in ("zeros", "border"):
        raise ValueError(f"bilinear_grid_sample supports zeros/border padding, not {padding_mode!r}")
    N, C, H, W = input.shape
    Ho, Wo = grid.shape[1:3]
    x = _unnormalise(grid[..., 0], W, align_corners)
    y = _unnormalise(grid[..., 1], H, align_corners)
    if padding_mode == "border":
        x, y = x.clamp(0, W - 1), y.clamp(0, H - 1)
    x0, y0 = x.detach().floor(), y.detach().floor()
    wx1, wy1 = x - x0, y - y0
    flat = input.reshape(N, C, H * W)
    out = input.new_zeros(())
    for xi, wx in ((x0, 1 - wx1), (x0 + 1, wx1)):
        for yi, wy in ((y0, 1 - wy1), (y0 + 1, wy1)):
            inside = ((xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)).to(input.dtype)
            index = (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)).long().reshape(N, 1, Ho * Wo).expand(N, C, -1)
            corner = flat.gather(2, index).reshape(N, C, Ho, Wo)
            out = out + corner * (wx * wy * inside)[:, None]
    return out


class ForwardADGridSample(TorchFunctionMode):
    """While active, bilinear 4-D `F.grid_sample` calls run as `bilinear_grid_sample` (forward-AD capable).

    Other modes (nearest, bicubic, reflection padding, 5-D) pass through unchanged.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.grid_sample:
            bound = _GRID_SAMPLE_SIGNATURE.bind(*args, **kwargs)
            bound.apply_defaults()
            a = bound.arguments
            if a["mode"] == "bilinear" and a["padding_mode"] in ("zeros", "border") and a["input"].dim() == 4:
                return bilinear_grid_sample(a["input"], a["grid"], a["padding_mode"], bool(a["align_corners"]))
        return func(*args, **kwargs)


def _basis_tangents(position: torch.Tensor, quaternion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(7, *L, 3) and (7, *L, 4): tangent k is the unit vector e_k of the 7 pose coordinates, for every pose."""
    eye = torch.eye(POSE_DIMS, dtype=position.dtype, device=position.device)
    shape = (POSE_DIMS,) + (1,) * (position.dim() - 1)
    tp = eye[:, :3].reshape(*shape, 3).expand(POSE_DIMS, *position.shape)
    tq = eye[:, 3:].reshape(*shape, 4).expand(POSE_DIMS, *quaternion.shape)
    return tp.contiguous(), tq.contiguous()


def embedding_jacobian(
    embed_fn: EmbedFn,
    position: torch.Tensor,
    quaternion: torch.Tensor,
    method: Literal["forward", "double_vjp"] = "forward",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Embeddings E (*L, D...) = embed_fn(position (*L, 3), quaternion (*L, 4)) and J (7, *L, D...).

    J[k, l] = dE[l] / da[l, k] (pose coordinate k of candidate l). Neither carries a graph.
    embed_fn must be row-wise (E[l] depends only on pose l); to bound memory let it chunk
    (e.g. `support_embeddings(..., chunk=...)`): the 7 tangents ride along inside each chunk.
    """
    position, quaternion = position.detach(), quaternion.detach()
    if method == "forward":
        tp, tq = _basis_tangents(position, quaternion)

        def tangent(dp: torch.Tensor, dq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return cast(tuple[torch.Tensor, torch.Tensor], torch.func.jvp(embed_fn, (position, quaternion), (dp, dq)))

        with torch.no_grad(), ForwardADGridSample():
            # torch annotates out_dims without the None entries it accepts inside a tuple
            E, J = torch.func.vmap(tangent, out_dims=(None, 0))(tp, tq)  # type: ignore[arg-type]
        return E, J
    if method == "double_vjp":
        return _double_vjp_jacobian(embed_fn, position, quaternion)
    raise ValueError(f"unknown method {method!r}; use 'forward' or 'double_vjp'")


def _double_vjp_jacobian(embed_fn: EmbedFn, position: torch.Tensor, quaternion: torch.Tensor):
    p, q = position.clone().requires_grad_(True), quaternion.clone().requires_grad_(True)
    with torch.enable_grad():
        E = embed_fn(p, q)
        u = torch.zeros_like(E, requires_grad=True)
        gp, gq = torch.autograd.grad(E, (p, q), u, create_graph=True)  # linear in u
        g = torch.cat([gp, gq], -1)  # (*L, 7)
        J = torch.stack(
            [torch.autograd.grad(g[..., k].sum(), u, retain_graph=k < POSE_DIMS - 1)[0] for k in range(POSE_DIMS)]
        )
    return E.detach(), J


def _contract(J: torch.Tensor, dQ_dE: torch.Tensor, lead: int) -> tuple[torch.Tensor, torch.Tensor]:
    """J^T dQ/dE: (7, *L, D...) x (*L, D...) -> grad_pos (*L, 3), grad_quat (*L, 4)."""
    g = (J * dQ_dE).flatten(1 + lead).sum(-1).movedim(0, -1)
    return g[..., :3], g[..., 3:]


def value_and_pose_gradient(
    readout: nn.Module, E: torch.Tensor, J: torch.Tensor, create_graph: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Q (*L,), grad_pos (*L, 3), grad_quat (*L, 4) from embeddings E and their pose Jacobian J.

    E and J are data (detached); Q and, with create_graph, the gradients are differentiable
    in the readout's weights (only the readout is differentiated twice). readout must map
    E (*L, D...) to (*L,) row-wise, as `GraspValueReadout` does.
    """
    E = E.detach().requires_grad_(True)
    with torch.enable_grad():
        Q = readout(E)
        (dQ_dE,) = torch.autograd.grad(Q.sum(), E, create_graph=create_graph)
    grad_pos, grad_quat = _contract(J.detach(), dQ_dE, Q.dim())
    return Q, grad_pos, grad_quat


def naive_value_and_pose_gradient(
    readout: nn.Module, embed_fn: EmbedFn, position: torch.Tensor, quaternion: torch.Tensor, create_graph: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The same as `value_and_pose_gradient(readout, *embedding_jacobian(...))`, by autograd through
    everything (create_graph=True keeps the backbone's backward graph for the weight update).

    Backpropagate the loss with `loss.backward(inputs=list(readout.parameters()))` (or
    `torch.autograd.grad`): a plain `backward()` also differentiates into the pose leaves made
    here, through the backbone's second derivatives, for nothing.
    """
    p, q = position.detach().requires_grad_(True), quaternion.detach().requires_grad_(True)
    with torch.enable_grad():
        Q = readout(embed_fn(p, q))
        grad_pos, grad_quat = torch.autograd.grad(Q.sum(), (p, q), create_graph=create_graph)
    return Q, grad_pos, grad_quat
