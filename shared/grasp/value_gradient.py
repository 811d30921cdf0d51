"""The grasp value and its gradient to the poses, written out by hand for frozen weights.

The policy asks one thing of the grasp model at every step: Q(o, a) for a batch of candidate
poses and dQ/da (thesis 3.2.4). Through autograd that is a graph of ~150 operations over every
support-pose query of the whole batch: every intermediate is kept until the backward, each
nonlinearity is one pass forward and one back over tensors of tens of MB, the readout's inputs
are concatenated (and its backward splits them again), and autograd's bookkeeping runs once
per node. `make bench` (policy.md, "profile") shows where the eager step goes on 2 CPU cores.

`PoseValue` computes the same numbers for a frozen backbone and a dGrasp-style readout
(`GraspValueReadout`): the forward and the backward chain rule written out, run over chunks of
candidates small enough that a chunk's activations stay in the CPU's caches between its forward
and its backward, with

- the field's input built in one buffer ([PE(x), PE(d), features, colour]) and met by one
  matmul, and the 4 readout activations written by the field straight into one (4, rows, W)
  buffer that one batched matmul reads (no stack, no concatenation, no split in the backward);
- ReLU and ELU backwards read the saved outputs in one fused kernel each (`threshold_backward`,
  `elu_backward(is_result=True)`): no masks stored;
- the bilinear samples' gradient to the sample positions from ATen's own grid-sampler backward
  with the input gradient switched off;
- only the quaternion's normalisation and rotation matrix left to autograd (c x 4 numbers).

Values and pose gradients equal autograd's through `GraspValueModel.values` up to float
rounding (`tests/test_value_gradient.py`, 1e-4 at small and tiny). What it does not cover (the
CLIP readout, a backbone in training) stays on autograd: `supports` says which.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.profiler import record_function

from shared.grasp.poses import quat_to_matrix
from shared.grasp.readout import GraspValueReadout
from shared.nerf.field import MultiViewField, ResBlock, SourceViews

ROWS_PER_CHUNK = 8192  # field rows (views x candidates x 42 queries) per chunk: 1 MB per width-32 activation


def supports(model) -> bool:
    """Whether `PoseValue` computes this model's value: a plain readout over a frozen backbone."""
    frozen = not any(p.requires_grad for p in model.backbone.parameters())
    return (
        type(model.readout) is GraspValueReadout
        and model.variant != "clip"
        and frozen
        and not model.readout.training
        and model.readout.cfg.num_activations == 1 + len(model.backbone.fine.f2)
    )


@dataclass(frozen=True)
class _Block:
    w0: torch.Tensor  # (out, in)
    b0: torch.Tensor
    w1: torch.Tensor
    b1: torch.Tensor

    @staticmethod
    def of(block) -> _Block:
        return _Block(
            block.fc0.weight.detach(), block.fc0.bias.detach(), block.fc1.weight.detach(), block.fc1.bias.detach()
        )


def _relu_block_forward(blk: _Block, x: torch.Tensor, out: torch.Tensor | None = None):
    """`ResBlock`: x + fc1(relu(fc0(relu(x)))) -> (out, relu(fc0(relu(x)))) (the second for the backward)."""
    r1 = torch.addmm(blk.b0, torch.relu(x), blk.w0.t()).relu_()
    out = torch.addmm(blk.b1, r1, blk.w1.t(), out=out)
    return out.add_(x), r1


def _relu_block_backward(blk: _Block, x: torch.Tensor, r1: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """d(loss)/dx of a ResBlock given d(loss)/d(output) `g`, its input x and its inner ReLU's output r1."""
    t = torch.ops.aten.threshold_backward(g @ blk.w1, r1, 0.0)
    u = torch.ops.aten.threshold_backward(t @ blk.w0, x, 0.0)
    return u.add_(g)


def _elu_grad(g: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """ELU's backward from its output y (alpha 1): g where y > 0, g * (y + 1) elsewhere."""
    return torch.ops.aten.elu_backward(g, 1.0, 1.0, 1.0, True, y)


def _pe_grad(enc: torch.Tensor, g: torch.Tensor, frequencies: int, scales: torch.Tensor) -> torch.Tensor:
    """d/dx of `positional_encoding(x, F)` = [x, sin(s_k x), cos(s_k x)], from the encoding itself."""
    if frequencies == 0:
        return g
    D = 3
    n = enc.shape[0]
    sin, cos = enc[:, D : D + frequencies * D], enc[:, D + frequencies * D :]
    gs, gc = g[:, D : D + frequencies * D], g[:, D + frequencies * D :]
    term = (cos * gs - sin * gc).view(n, frequencies, D) * scales[:, None]
    return g[:, :D] + term.sum(1)


class PoseValue:
    """value_fn(positions (n, 3), quaternions (n, 4)) -> values (n,) of one encoded observation,
    summed over its batch (the views of a 1-view model, thesis eq. 3.28), as `summed_values`;
    `value_and_grad` also gives the gradients to both, as `torch.autograd.grad` of their sum."""

    def __init__(self, model, sources: SourceViews, rows_per_chunk: int = ROWS_PER_CHUNK):
        if not supports(model):
            raise ValueError("PoseValue needs a frozen backbone and a plain grasp value readout in eval mode")
        field: MultiViewField = model.backbone.fine
        readout: GraspValueReadout = model.readout
        self.sources = sources
        self.geometry = model.geometry
        cfg = field.cfg
        self.pf, self.df = cfg.position_frequencies, cfg.direction_frequencies
        dev, dt = sources.features.device, sources.features.dtype
        self.p_scales = (2.0 ** torch.arange(self.pf, dtype=dt, device=dev)) * torch.pi
        self.d_scales = (2.0 ** torch.arange(self.df, dtype=dt, device=dev)) * torch.pi
        self.w_in, self.b_in = field.input.weight.detach(), field.input.bias.detach()
        self.w_in_t = self.w_in.t().contiguous()
        self.f1 = [_Block.of(b) for b in field.f1]
        self.f2 = [_Block.of(b) for b in field.f2]
        assert all(isinstance(b, ResBlock) for b in [*field.f1, *field.f2])
        spb = readout.support_pose
        per_activation: list[torch.nn.Linear] = list(spb.per_activation)  # type: ignore[arg-type]
        self.l_w = torch.stack([layer.weight.detach() for layer in per_activation])  # (A, pose_width, W)
        self.l_wt = self.l_w.transpose(1, 2).contiguous()  # (A, W, pose_width)
        self.l_b = torch.stack([layer.bias.detach() for layer in per_activation])[:, None, :]
        pw = readout.cfg.pose_width
        A = readout.cfg.num_activations
        fuse = spb.fuse.weight.detach()  # (pose_width, A * pose_width)
        self.fuse_parts = [fuse[:, a * pw : (a + 1) * pw].contiguous() for a in range(A)]  # (pw, pw) each
        self.fuse_parts_t = [p.t().contiguous() for p in self.fuse_parts]
        self.fuse_b = spb.fuse.bias.detach()
        sc = readout.scale
        self.scale = _Block(sc.fc0.weight.detach(), sc.fc0.bias.detach(), sc.fc1.weight.detach(), sc.fc1.bias.detach())
        self.scale_short = sc.shortcut.weight.detach() if isinstance(sc.shortcut, torch.nn.Linear) else None
        rs = readout.res
        self.res = _Block(rs.fc0.weight.detach(), rs.fc0.bias.detach(), rs.fc1.weight.detach(), rs.fc1.bias.detach())
        self.res_short = rs.shortcut.weight.detach() if isinstance(rs.shortcut, torch.nn.Linear) else None
        self.head_w, self.head_b = readout.head.weight.detach(), readout.head.bias.detach()
        self.pose_width, self.num_activations = pw, A
        # the cameras, flattened over (batch, view)
        B, V = sources.features.shape[:2]
        self.B, self.V = B, V
        cfw = sources.camera_from_world.reshape(B * V, 4, 4)
        self.cam_R, self.cam_t = cfw[:, :3, :3], cfw[:, :3, 3]
        K = sources.K.reshape(B * V, 3, 3)
        self.fx, self.fy, self.cx, self.cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
        self.H, self.W = sources.images.shape[-2:]
        self.feats = sources.features.flatten(0, 1)
        self.imgs = sources.images.flatten(0, 1)
        offsets, axes = self.geometry.support_frames(dt, dev)
        self.offsets, self.axes = offsets, axes
        self.P = offsets.shape[0]
        self.pe_x, self.pe_d = 3 * (1 + 2 * self.pf), 3 * (1 + 2 * self.df)
        self.chunk = max(1, rows_per_chunk // (B * V * self.P))

    # --- the public face -------------------------------------------------------------------------
    def __call__(self, position: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
        """Q (n,); differentiable in the poses where autograd asks for it (the policy's
        `torch.autograd.grad`): then the gradient is computed with the value, by hand."""
        if torch.is_grad_enabled() and (position.requires_grad or quaternion.requires_grad):
            return _ValueWithGradient.apply(self, position, quaternion)
        with torch.no_grad():
            return self._run(position, quaternion, False)[2]

    def value_and_grad(self, position: torch.Tensor, quaternion: torch.Tensor):
        """(dQ/dposition (n, 3), dQ/dquaternion (n, 4), Q (n,)), Q summed over the observation's batch."""
        return self._run(position, quaternion, True)

    # --- the whole batch: geometry once, the networks chunk by chunk -------------------------------
    def _run(self, pos: torch.Tensor, quat: torch.Tensor, backward: bool):
        with torch.enable_grad() if backward else torch.no_grad():
            q = quat.detach().requires_grad_(backward)
            R = quat_to_matrix(q)  # (m, 3, 3): the only part left to autograd
        with torch.no_grad():
            with record_function("value: geometry"):
                geo = self._geometry(pos.detach(), R.detach())
            m, P = pos.shape[0], self.P
            g_inp = torch.empty_like(geo.inp) if backward else None
            values = []
            for s in range(0, m, self.chunk):
                rows = slice(s * P, min(m, s + self.chunk) * P)
                values.append(self._networks(geo.inp[:, rows], None if g_inp is None else g_inp[:, rows]))
            values_t = torch.cat(values)
            if g_inp is None:
                return None, None, values_t
            with record_function("value: geometry backward"):
                g_points, g_dirs = self._geometry_backward(geo, g_inp)
        g_points, g_dirs = g_points.view(m, P, 3), g_dirs.view(m, P, 3)
        g_pos = g_points.sum(1)
        g_R = torch.einsum("cki,kj->cij", g_points, self.offsets) + torch.einsum("cki,kj->cij", g_dirs, self.axes)
        with torch.enable_grad():
            (g_quat,) = torch.autograd.grad(R, q, g_R)
        return g_pos, g_quat, values_t

    def _geometry(self, pos: torch.Tensor, R: torch.Tensor) -> _Geometry:
        """SPD queries of every candidate, in every camera's frame, projected, sampled, encoded."""
        m, P, BV = pos.shape[0], self.P, self.B * self.V
        points = pos[:, None, :] + torch.einsum("cij,kj->cki", R, self.offsets)  # (m, P, 3), as `decompose`
        dirs = torch.einsum("cij,kj->cki", R, self.axes)
        n = m * P
        # the same arithmetic as `sample_views` (a matrix times each column vector), so that the sample
        # positions are its bits: bilinear sampling's gradient jumps where a sample crosses a pixel edge
        x = (self.cam_R[:, None] @ points.reshape(1, n, 3, 1)).squeeze(-1) + self.cam_t[:, None, :]
        d = (self.cam_R[:, None] @ dirs.reshape(1, n, 3, 1)).squeeze(-1)
        z = x[..., 2]
        zc = z.clamp_min(1e-4)
        u = self.fx[:, None] * x[..., 0] / zc + self.cx[:, None]
        v = self.fy[:, None] * x[..., 1] / zc + self.cy[:, None]
        grid = torch.stack([(u + 0.5) / self.W * 2 - 1, (v + 0.5) / self.H * 2 - 1], -1).view(BV, 1, n, 2)
        feats = F.grid_sample(self.feats, grid, align_corners=False, padding_mode="border")  # (BV, C, 1, n)
        rgb = F.grid_sample(self.imgs, grid, align_corners=False, padding_mode="border")
        d_norm = d.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        dn = d / d_norm
        # the field's input in one pass: [PE(x), PE(d / |d|), features, colour], rows (BV, n)
        C = feats.shape[1]
        inp = torch.cat(
            [
                *_pe_parts(x, self.p_scales),
                *_pe_parts(dn, self.d_scales),
                feats.view(BV, C, n).transpose(1, 2),
                rgb.view(BV, 3, n).transpose(1, 2),
            ],
            -1,
        )
        # samples behind a camera are zero (`sample_views`); the policy's candidates never are, so the
        # mask is only applied when some are
        behind = z <= 1e-4
        in_front = None
        if bool(behind.any()):
            in_front = (~behind).to(x.dtype)[..., None]  # (BV, n, 1)
            inp[..., self.pe_x + self.pe_d :].mul_(in_front)
        return _Geometry(x, z, zc, grid, in_front, dn, d_norm, inp)

    def _geometry_backward(self, geo: _Geometry, g_inp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """d/d(world points) and d/d(world directions) (n, 3) from d/d(field input) (BV, n, in)."""
        BV, n = g_inp.shape[:2]
        pe_x, pe_d = self.pe_x, self.pe_d
        C = self.feats.shape[1]
        # the samples: their gradient to the sample positions (grid), masked as the forward was
        g_s = g_inp[..., pe_x + pe_d :]  # (BV, n, C + 3)
        if geo.in_front is not None:
            g_s = g_s * geo.in_front
        g_feat = g_s[..., :C].transpose(1, 2).reshape(BV, C, 1, n)
        g_rgb = g_s[..., C:].transpose(1, 2).reshape(BV, 3, 1, n)
        mask = [False, True]
        _, g_grid = torch.ops.aten.grid_sampler_2d_backward(g_feat, self.feats, geo.grid, 0, 1, False, mask)
        _, g_grid2 = torch.ops.aten.grid_sampler_2d_backward(g_rgb, self.imgs, geo.grid, 0, 1, False, mask)
        g_grid = (g_grid + g_grid2).view(BV, n, 2)
        g_u, g_v = g_grid[..., 0] * (2 / self.W), g_grid[..., 1] * (2 / self.H)
        # positional encodings and the projection -> the camera-frame point and direction
        flat_inp, flat_g = geo.inp.view(BV * n, -1), g_inp.view(BV * n, -1)
        g_x = _pe_grad(flat_inp[:, :pe_x], flat_g[:, :pe_x], self.pf, self.p_scales).view(BV, n, 3)
        fx, fy, x, zc = self.fx[:, None], self.fy[:, None], geo.x, geo.zc
        gx0 = g_u * fx / zc
        gx1 = g_v * fy / zc
        gz = -(g_u * fx * x[..., 0] + g_v * fy * x[..., 1]) / (zc * zc) * (geo.z >= 1e-4)
        g_x = g_x + torch.stack([gx0, gx1, gz], -1)
        g_dn = _pe_grad(flat_inp[:, pe_x : pe_x + pe_d], flat_g[:, pe_x : pe_x + pe_d], self.df, self.d_scales).view(
            BV, n, 3
        )
        g_d = (g_dn - geo.dn * (geo.dn * g_dn).sum(-1, keepdim=True)) / geo.d_norm
        # back to the world frame, summed over the cameras
        return torch.matmul(g_x, self.cam_R).sum(0), torch.matmul(g_d, self.cam_R).sum(0)

    def _networks(self, inp: torch.Tensor, g_inp: torch.Tensor | None) -> torch.Tensor:
        """Field trunk and readout on one chunk's inputs (BV, c P, in) -> values (c,), summed over
        the batch; with `g_inp`, d(sum of values)/d(input) written into it."""
        with record_function("value: field"):
            acts, f1_saved, f2_saved = self._field_forward(inp)
        with record_function("value: readout"):
            values, saved = self._readout_forward(acts, inp.shape[1] // self.P)
        if g_inp is None:
            return values
        with record_function("value: readout backward"):
            gA = self._readout_backward(*saved)
        with record_function("value: field backward"):
            self._field_backward(gA, acts, f2_saved, f1_saved, g_inp)
        return values

    def _field_forward(self, inp: torch.Tensor):
        """The trunk on (BV, n, in) -> the readout's activations (A, B n, W): f1's view-mean, then
        each f2 block's output, in one buffer; and what the backward reads."""
        BV, n = inp.shape[:2]
        B = self.B
        # a batched matmul over the cameras reads the chunk's rows where they are (no copy)
        h = torch.baddbmm(self.b_in, inp, self.w_in_t.expand(BV, -1, -1)).view(BV * n, -1)
        Wd = h.shape[1]
        acts = torch.empty(self.num_activations, B * n, Wd, dtype=h.dtype, device=h.device)
        f1_saved = []
        for i, blk in enumerate(self.f1):
            last = i == len(self.f1) - 1 and self.V == 1
            out, r1 = _relu_block_forward(blk, h, out=acts[0] if last else None)
            f1_saved.append((h, r1))
            h = out
        if self.V > 1:
            torch.mean(h.view(B, self.V, n, Wd), dim=1, out=acts[0].view(B, n, Wd))
        f2_saved = []
        for i, blk in enumerate(self.f2):
            _, r1 = _relu_block_forward(blk, acts[i], out=acts[i + 1])
            f2_saved.append(r1)
        return acts, f1_saved, f2_saved

    def _readout_forward(self, acts: torch.Tensor, c: int):
        """Values (c,) summed over the batch from the activations (A, B c P, W); what the backward reads."""
        B, P = self.B, self.P
        E = torch.baddbmm(self.l_b, acts, self.l_wt)  # (A, B n, pose_width)
        F.elu(E, inplace=True)
        X = torch.addmm(self.fuse_b, E[0], self.fuse_parts_t[0])
        for a in range(1, self.num_activations):
            X.addmm_(E[a], self.fuse_parts_t[a])
        Xc = X.view(B * c, P * self.pose_width)  # pose-major, as the readout flattens them
        Hs, scale_saved = _elu_block_forward(self.scale, self.scale_short, Xc)
        Hr, res_saved = _elu_block_forward(self.res, self.res_short, Hs)
        Zh = F.elu(Hr)
        values = torch.addmm(self.head_b, Zh, self.head_w.t()).view(B, c).sum(0)
        return values, (Zh, res_saved, scale_saved, E)

    def _readout_backward(self, Zh, res_saved, scale_saved, E) -> torch.Tensor:
        """d(sum of values)/d(the 4 activations) (A, B n, W)."""
        g = _elu_grad(self.head_w.expand_as(Zh), Zh)
        g = _elu_block_backward(self.res, self.res_short, res_saved, g)
        gX = _elu_block_backward(self.scale, self.scale_short, scale_saved, g).view(-1, self.pose_width)
        gE = torch.empty_like(E)
        for a in range(self.num_activations):
            torch.mm(gX, self.fuse_parts[a], out=gE[a])
        gE = _elu_grad(gE, E)
        return torch.bmm(gE, self.l_w)  # (A, B n, W)

    def _field_backward(self, gA, acts, f2_saved, f1_saved, g_inp: torch.Tensor) -> None:
        """d(sum of values)/d(field input), written into g_inp (BV, n, in)."""
        BV, n = g_inp.shape[:2]
        B, Wd = self.B, acts.shape[-1]
        gh = gA[-1]
        for i in range(len(self.f2) - 1, -1, -1):
            gh = _relu_block_backward(self.f2[i], acts[i], f2_saved[i], gh).add_(gA[i])
        if self.V > 1:
            gh = (gh.view(B, 1, n, Wd) / self.V).expand(B, self.V, n, Wd).reshape(BV * n, Wd)
        for (hin, r1), blk in zip(reversed(f1_saved), reversed(self.f1), strict=True):
            gh = _relu_block_backward(blk, hin, r1, gh)
        g_inp.copy_((gh @ self.w_in).view(BV, n, -1))


class _ValueWithGradient(torch.autograd.Function):
    """Q as one autograd node whose backward scales the gradient computed with the value."""

    @staticmethod
    def forward(ctx, fn: PoseValue, position: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
        g_pos, g_quat, values = fn.value_and_grad(position, quaternion)
        ctx.save_for_backward(g_pos, g_quat)
        return values

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        g_pos, g_quat = ctx.saved_tensors
        return None, grad[:, None] * g_pos, grad[:, None] * g_quat


@dataclass
class _Geometry:
    """What the geometry's backward reads: camera-frame points (BV, n, 3), their depth, clamped
    depth, the sampling grid, the in-front mask, unit directions and their norms, the field input."""

    x: torch.Tensor
    z: torch.Tensor
    zc: torch.Tensor
    grid: torch.Tensor
    in_front: torch.Tensor | None  # None: every sample in front of its camera
    dn: torch.Tensor
    d_norm: torch.Tensor
    inp: torch.Tensor


def _pe_parts(x: torch.Tensor, scales: torch.Tensor) -> list[torch.Tensor]:
    """The parts of `positional_encoding(x, F)`: [x, sin(s_k x), cos(s_k x)] (frequency-major)."""
    if scales.shape[0] == 0:
        return [x]
    angles = (x[..., None, :] * scales[:, None]).flatten(-2)
    return [x, torch.sin(angles), torch.cos(angles)]


def _elu_block_forward(blk: _Block, short: torch.Tensor | None, x: torch.Tensor):
    """`ScaleResBlock`: shortcut(x) + fc1(elu(fc0(elu(x)))) -> (out, what the backward reads)."""
    y0 = F.elu(x)
    y1 = F.elu(torch.addmm(blk.b0, y0, blk.w0.t()), inplace=True)
    out = torch.addmm(blk.b1, y1, blk.w1.t())
    out = out.addmm_(x, short.t()) if short is not None else out.add_(x)
    return out, (y0, y1)


def _elu_block_backward(blk: _Block, short: torch.Tensor | None, saved, g: torch.Tensor) -> torch.Tensor:
    y0, y1 = saved
    t = _elu_grad(g @ blk.w1, y1)
    u = _elu_grad(t @ blk.w0, y0)
    return u.addmm_(g, short) if short is not None else u.add_(g)
