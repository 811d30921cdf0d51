"""`--compile`: the activations compilation uses, the switch, the eager fallback, compiled against eager,
and the policy path's savings that must not change a bit (heads skipped, glibc's freed blocks kept)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import torch

from shared.base.host_memory import ENV_OFF, keep_freed_memory
from shared.config.policy import PolicyConfig
from shared.config.presets import get_preset
from shared.engine import compilation
from shared.geometry.workspace import Workspace
from shared.grasp.model import GraspValueModel, observation_value_fn
from shared.grasp.policy import optimise
from shared.grasp.poses import uniform_poses
from shared.nerf.activations import EAGER, FROM_OUTPUTS, activations_of, use_activations
from shared.nerf.model import MVNeRF


def test_activation_forms_agree():
    x = torch.linspace(-3, 3, 601, dtype=torch.float32).requires_grad_(True)
    w = torch.randn(601, generator=torch.Generator().manual_seed(0))
    for eager, ours, exact in ((EAGER.relu, FROM_OUTPUTS.relu, True), (EAGER.elu, FROM_OUTPUTS.elu, False)):
        (g_ref,) = torch.autograd.grad((eager(x) * w).sum(), x)
        (g,) = torch.autograd.grad((ours(x) * w).sum(), x)
        assert torch.equal(ours(x), eager(x))
        if exact:
            assert torch.equal(g, g_ref)
        else:
            torch.testing.assert_close(g, g_ref, rtol=1e-6, atol=1e-7)


def _model(views: int, seed: int = 0) -> GraspValueModel:
    torch.manual_seed(seed)
    model = GraspValueModel.create(MVNeRF(get_preset("tiny").nerf), views, "dgrasp")
    model.freeze_backbone()
    model.readout.eval()
    return model


def _observation(seed: int = 0):
    """Three calibrated views looking down at the workspace from 0.6 m (random images)."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(3, 3, 60, 80, generator=g)
    K = torch.tensor([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]]).expand(3, 3, 3).clone()
    cfw = torch.eye(4).expand(3, 4, 4).clone()
    cfw[:, 1, 1], cfw[:, 2, 2] = -1.0, -1.0  # camera z looks down the world's -z
    cfw[:, 0, 3] = torch.tensor([-0.05, 0.0, 0.05])
    cfw[:, 2, 3] = 0.6
    return images, K, cfw


def test_models_start_eager_and_switch():
    model = _model(1)
    acts = [m.acts for m in model.modules() if hasattr(m, "acts")]
    assert acts and all(a is EAGER for a in acts)
    with activations_of(model, FROM_OUTPUTS):
        assert all(m.acts is FROM_OUTPUTS for m in model.modules() if hasattr(m, "acts"))
    assert all(m.acts is EAGER for m in model.modules() if hasattr(m, "acts"))  # its own again
    use_activations(model, FROM_OUTPUTS)
    assert all(m.acts is FROM_OUTPUTS for m in model.modules() if hasattr(m, "acts"))


def test_field_activations_are_forwards_bit_for_bit():
    model = _model(3)
    images, K, cfw = _observation()
    sources = model.encode(images[None], K[None], cfw[None])
    pos, quat = uniform_poses(32, Workspace(), torch.Generator().manual_seed(1))
    dirs = quat[:, :3] / quat[:, :3].norm(dim=-1, keepdim=True)
    full = model.backbone.query(sources, pos[None], dirs[None]).activations
    only = model.backbone.query_activations(sources, pos[None], dirs[None])
    assert torch.equal(full.f1_mean, only.f1_mean)
    assert all(torch.equal(a, b) for a, b in zip(full.f2, only.f2, strict=True))


def test_keep_freed_memory(monkeypatch):
    assert keep_freed_memory() is True  # glibc (Linux): both settings accepted
    monkeypatch.setenv(ENV_OFF, "1")
    assert keep_freed_memory() is False


def test_resolve_modes(monkeypatch, caplog):
    assert compilation.resolve("off", "cpu") is False
    assert compilation.resolve("auto", "cpu") is False  # measured no faster on CPU (shared.engine.compilation)
    assert compilation.resolve("off", "cuda") is False
    if compilation.missing_toolchain() is None:
        assert compilation.resolve("on", "cpu") is True
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    assert "no C++ compiler" in (compilation.missing_toolchain() or "")
    compilation._say_once.cache_clear()
    with caplog.at_level(logging.WARNING, logger="fedgrasp.compile"):
        assert compilation.resolve("auto", "cpu") is False
        assert not caplog.records  # auto is off on CPU, silently
        assert compilation.resolve("on", "cpu") is False
        assert compilation.resolve("on", "cpu") is False
    assert len(caplog.records) == 1 and "running eager" in caplog.records[0].getMessage()
    monkeypatch.delenv("CXX")
    assert compilation.resolve("on", "meta") is False


def test_cache_dir_follows_env(monkeypatch, tmp_path):
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv(compilation.CACHE_ENV, str(tmp_path))
    monkeypatch.delenv(compilation.INDUCTOR_CACHE_ENV, raising=False)
    assert compilation.cache_dir() == tmp_path / "inductor"
    assert compilation.use_cache_dir() == tmp_path / "inductor" and (tmp_path / "inductor").is_dir()
    monkeypatch.setenv(compilation.INDUCTOR_CACHE_ENV, default_cache_dir())  # what inductor sets itself
    assert compilation.use_cache_dir() == tmp_path / "inductor"
    monkeypatch.setenv(compilation.INDUCTOR_CACHE_ENV, str(tmp_path / "mine"))  # the user's choice stands
    assert compilation.use_cache_dir() == tmp_path / "mine"


def test_failed_compilation_runs_eager(monkeypatch, tmp_path, caplog):
    """A machine whose compiler breaks: the function still runs (eager) and says so once."""
    import torch._inductor.config as inductor_config

    torch._dynamo.reset()
    monkeypatch.setenv(compilation.INDUCTOR_CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(inductor_config.cpp, "cxx", (None, "/nonexistent/g++"))
    compilation._say_once.cache_clear()

    def f(x):
        return torch.sin(x) * 2 + 1

    fn = compilation.compiled(f, "a test function")
    x = torch.randn(64)
    with caplog.at_level(logging.WARNING, logger="fedgrasp.compile"):
        assert torch.equal(fn(x), f(x))
        assert torch.equal(fn(x), f(x))
    torch._dynamo.reset()
    assert len(caplog.records) == 1 and "running it eager" in caplog.records[0].getMessage()


@pytest.mark.slow
@pytest.mark.skipif(
    compilation.missing_toolchain() is not None,
    reason="needs g++ (or $CXX) and Python.h: inductor's CPU backend builds C++ kernels; without them --compile runs eager, tested above",
)
def test_compiled_value_and_gradients_equal_eager(monkeypatch):
    """Values and pose gradients of the compiled value step against eager: 1-view (3 views summed)
    and 3-view models, at the shrinking batch sizes pruning hands it, then a pruned ascent.

    Cold, its graphs compile for about 8 minutes on 2 cores, so inductor's cache is kept between
    runs of the suite in ~/.cache/fedgrasp-tests/inductor ($FEDGRASP_TEST_INDUCTOR_CACHE): the
    cache is keyed by the graphs and inductor's settings, so a changed model compiles anew."""
    cache = os.environ.get("FEDGRASP_TEST_INDUCTOR_CACHE") or str(
        Path.home() / ".cache" / "fedgrasp-tests" / "inductor"
    )
    monkeypatch.setenv(compilation.INDUCTOR_CACHE_ENV, cache)
    torch._dynamo.reset()
    images, K, cfw = _observation()
    pos0, quat0 = uniform_poses(64, Workspace(), torch.Generator().manual_seed(2))
    for views in (1, 3):
        model, compiled_model = _model(views), _model(views)
        eager = observation_value_fn(model, images, K, cfw)
        fast = observation_value_fn(compiled_model, images, K, cfw, compile=True)
        for n in (64, 32, 16):
            results = []
            for fn in (eager, fast):
                p, q = pos0[:n].clone().requires_grad_(True), quat0[:n].clone().requires_grad_(True)
                v = fn(p, q)
                results.append((v.detach(), *torch.autograd.grad(v.sum(), (p, q))))
            for a, b in zip(*results, strict=True):
                torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4 * float(a.abs().max()))
        assert all(m.acts is EAGER for m in compiled_model.modules() if hasattr(m, "acts"))  # restored
        cfg = PolicyConfig(candidates=64, steps=6, batch=64, prune_every=2, prune_keep=0.5, prune_min=8)
        ranked = optimise(fast, Workspace(), cfg, generator=torch.Generator().manual_seed(3))
        ref = optimise(eager, Workspace(), cfg, generator=torch.Generator().manual_seed(3))
        assert len(ranked) == len(ref) == 16 and torch.isfinite(ranked.values).all()
        # each step's values and gradients agree to 1e-4 (above); over six Adam steps that rounding
        # grows, since Adam divides by the gradient's running RMS (a component near zero steps as far
        # as a large one) and pruning keeps whichever candidates rank higher: on one machine the best
        # value came out 0.3075 compiled against 0.3082 eager, 0.2 % apart
        torch.testing.assert_close(ranked.values[0], ref.values[0], rtol=1e-2, atol=1e-4)
    torch._dynamo.reset()
