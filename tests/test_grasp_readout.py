"""Support-pose embeddings from the tiny mVNeRF and the grasp value readout."""

import pytest
import torch
from synthetic import tiny_scene
from torch import nn
from torch.overrides import TorchFunctionMode

from shared.config.presets import get_preset
from shared.geometry.workspace import Workspace
from shared.grasp.embedding import support_embeddings
from shared.grasp.poses import uniform_poses
from shared.grasp.readout import GraspValueReadout, ReadoutConfig
from shared.grasp.spd import decompose
from shared.nerf.model import MVNeRF

DT = torch.float64


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MVNeRF(get_preset("tiny").nerf).to(DT).eval().requires_grad_(False)


def poses(B, N, seed=1):
    p, q = uniform_poses(B * N, Workspace(), torch.Generator().manual_seed(seed), dtype=DT)
    return p.reshape(B, N, 3), q.reshape(B, N, 4)


def test_embedding_shape_and_activation_order(model):
    sources = model.encode(*tiny_scene())
    p, q = poses(2, 3)
    emb = support_embeddings(model, sources, p, q)
    W = model.cfg.field.width
    assert emb.shape == (2, 3, 42, 4, W)
    points, dirs = decompose(p, q)
    acts = model.query(sources, points.reshape(2, 126, 3), dirs.reshape(2, 126, 3)).activations
    for slot, act in enumerate([acts.f1_mean, *acts.f2]):
        assert torch.allclose(emb[..., slot, :], act.reshape(2, 3, 42, W))


def test_encoding_once_equals_per_candidate_calls(model):
    scene = tiny_scene()
    p, q = poses(2, 4)
    batched = support_embeddings(model, model.encode(*scene), p, q)
    for n in range(4):
        alone = support_embeddings(model, model.encode(*scene), p[:, n : n + 1], q[:, n : n + 1])
        assert torch.allclose(batched[:, n : n + 1], alone, atol=1e-12)


def test_chunked_equals_unchunked(model):
    sources = model.encode(*tiny_scene())
    p, q = poses(2, 7)
    whole = support_embeddings(model, sources, p, q)
    for chunk in (1, 3, 7, 100):
        assert torch.allclose(support_embeddings(model, sources, p, q, chunk=chunk), whole, atol=1e-12)


def test_readout_output_shape():
    readout = GraspValueReadout(ReadoutConfig(), embed_width=8)
    assert readout(torch.randn(2, 5, 42, 4, 8)).shape == (2, 5)
    assert readout(torch.randn(7, 42, 4, 8)).shape == (7,)
    with pytest.raises(ValueError):
        readout(torch.randn(7, 41, 4, 8))


class CallRecorder(TorchFunctionMode):
    def __init__(self):
        super().__init__()
        self.names: set[str] = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.names.add(getattr(func, "__name__", str(func)))
        return func(*args, **(kwargs or {}))


def test_no_relu_anywhere():
    readout = GraspValueReadout(ReadoutConfig(), embed_width=8)
    rectifiers = (nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.PReLU, nn.Hardtanh)
    assert not any(isinstance(m, rectifiers) for m in readout.modules())
    emb = torch.randn(3, 42, 4, 8, requires_grad=True)
    with CallRecorder() as rec:
        torch.autograd.grad(readout(emb).sum(), emb)
    assert "elu" in rec.names
    assert not any("relu" in name or "hardtanh" in name for name in rec.names)


def test_second_derivatives_are_nonzero():
    torch.manual_seed(0)
    readout = GraspValueReadout(ReadoutConfig(), embed_width=8).to(DT)
    emb = torch.randn(3, 42, 4, 8, dtype=DT, requires_grad=True)
    (g,) = torch.autograd.grad(readout(emb).sum(), emb, create_graph=True)
    v = torch.randn_like(emb)
    (hv,) = torch.autograd.grad((g * v).sum(), emb, retain_graph=True)  # d2Q/dE2 v: exactly 0 for a ReLU net
    assert hv.abs().max() > 1e-6
    names, params = zip(*readout.named_parameters())
    mixed = torch.autograd.grad((g * v).sum(), params, allow_unused=True)  # d2Q/dE dpsi, the trajectory loss's
    unused = [n for n, m in zip(names, mixed) if m is None]
    assert unused == ["head.bias"]  # the only weight dQ/dE cannot depend on
    assert all(m.abs().max() > 0 for m in mixed if m is not None)
