"""One step of each training and of the policy at a preset's full scale, measured: the `paper`
preset proven on whatever machine is at hand before anyone rents a GPU for it.

On one rendered evaluation scene of the preset (its three fixed source views at the preset's
image size), with the preset's networks (random weights: timing and memory do not depend on
them):

- `backbone`: one mVNeRF training step (`shared.nerf.train.training_step`: the preset's rays and
  samples per target view) on `nerf_batch` samples, target = the first source view;
- `readout`: one dGrasp readout step (`shared.grasp.train.training_step`: pose loss over the
  preset's negatives and trajectory loss over its perturbations, ∇ₐQ through the frozen backbone)
  on `grasp_batch` 1-view samples, the demonstration a top-down grasp at the workspace's centre;
- `policy`: one value step (values and pose gradients, the 1-view model summed over the three
  views) on the first `candidates` of the preset's uniform candidates, eager or compiled.

Each step reports seconds, the peak memory it reached (CUDA: allocated by torch; CPU: the
process's peak resident set, which only grows), the FLOPs torch's FlopCounterMode counts in it
(matmuls, convolutions, attention), whether the weights it trains changed, and its loss. The
timed step runs outside the FLOP counter (a dispatch mode: it slows every op, and compiled code
does not run under it); the FLOPs come from a second, counted step of the same kind.
`fedgrasp scale-check` prints them; `tests/test_scale_check.py` runs them on CPU;
`make paper-check` runs them on CUDA.
"""

from __future__ import annotations

import dataclasses
import math
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from shared.config.presets import Preset
from shared.evaluation.episode import EpisodeConfig, open_scene
from shared.geometry.workspace import Workspace
from shared.grasp.model import GraspValueModel, observation_value_fn
from shared.grasp.poses import uniform_poses
from shared.grasp.train import make_optimizer as grasp_optimizer
from shared.grasp.train import training_step as grasp_step
from shared.nerf.data import view_tensors
from shared.nerf.model import MVNeRF
from shared.nerf.train import make_optimizer as nerf_optimizer
from shared.nerf.train import training_step as nerf_step

STEPS = ("backbone", "readout", "policy")


@dataclass(frozen=True)
class StepFigures:
    name: str
    batch: str  # what one step ran on
    seconds: float
    peak_gib: float
    gflop: float
    changed: bool  # the weights it trains moved (the policy step: the candidates' gradients are non-zero)
    loss: float  # the policy step: the mean value

    def ok(self) -> bool:
        return self.changed and math.isfinite(self.loss) and self.seconds > 0


def _peak_gib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _measured(
    device: torch.device, run: Callable[[], float], check: Callable[[], bool]
) -> tuple[float, float, float, bool]:
    """One `run()` (which returns its loss), timed, and `check()` right after it; then a second
    run, its FLOPs counted: (seconds, GFLOP, loss, check)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    loss = run()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - start
    checked = check()
    counter = FlopCounterMode(display=False)
    with counter:
        run()
    return seconds, counter.get_total_flops() / 1e9, loss, checked


def _snapshot(params) -> list[torch.Tensor]:
    return [p.detach().clone() for p in params]


def _moved(before: list[torch.Tensor], params) -> bool:
    return any(not torch.equal(b, p.detach()) for b, p in zip(before, params, strict=True))


def observe_scene(preset: Preset, seed: int = 0) -> dict[str, torch.Tensor]:
    """The three fixed source views of evaluation scene 0 of prism-clutter at the preset's image size."""
    r = preset.render
    scene = open_scene(EpisodeConfig("prism-clutter", 0, seed=seed, width=r.width, height=r.height))
    try:
        return view_tensors(scene.observe())
    finally:
        scene.close()


def check_steps(
    preset: Preset,
    device: torch.device,
    compile: bool,
    candidates: int = 256,
    nerf_batch: int = 1,
    grasp_batch: int = 1,
    views: dict[str, torch.Tensor] | None = None,
    seed: int = 0,
    steps: tuple[str, ...] = STEPS,
) -> list[StepFigures]:
    """The steps of the module docstring named in `steps`, in the order of `STEPS`."""
    views = observe_scene(preset, seed) if views is None else views
    torch.manual_seed(seed)
    backbone = MVNeRF(preset.nerf).to(device)
    images, K, cfw = (views[k].to(device) for k in ("images", "K", "camera_from_world"))
    generator = torch.Generator(device).manual_seed(seed)
    figures = []
    if "backbone" in steps:
        figures.append(_backbone_step(preset, backbone, images, K, cfw, views, nerf_batch, generator, device))
    model = GraspValueModel.create(backbone, 1, "dgrasp").to(device)
    model.freeze_backbone()
    if "readout" in steps:
        figures.append(_readout_step(preset, model, images, K, cfw, grasp_batch, generator, device))
    model.readout.eval()
    if "policy" in steps:
        figures.append(_policy_step(preset, model, images, K, cfw, candidates, compile, device, seed))
    return figures


def _backbone_step(preset, backbone, images, K, cfw, views, nerf_batch, generator, device) -> StepFigures:
    cfg = dataclasses.replace(preset.nerf_train, batch_size=nerf_batch)
    batch = {
        "src_images": images[None].expand(nerf_batch, -1, -1, -1, -1),
        "src_K": K[None].expand(nerf_batch, -1, -1, -1),
        "src_camera_from_world": cfw[None].expand(nerf_batch, -1, -1, -1),
        "tgt_image": images[:1].expand(nerf_batch, -1, -1, -1),
        "tgt_K": K[:1].expand(nerf_batch, -1, -1),
        "tgt_world_from_camera": views["world_from_camera"][:1].to(device).expand(nerf_batch, -1, -1),
    }
    optimizer = nerf_optimizer(backbone, cfg)
    before = _snapshot(backbone.parameters())
    seconds, gflop, loss, moved = _measured(
        device,
        lambda: nerf_step(backbone, optimizer, batch, cfg, generator)["loss"],
        lambda: _moved(before, backbone.parameters()),
    )
    s = preset.nerf.sampling
    return StepFigures(
        "backbone",
        f"{nerf_batch} x {cfg.rays_per_sample} rays x {s.coarse}+{s.fine} samples, 3 views",
        seconds,
        _peak_gib(device),
        gflop,
        moved,
        loss,
    )


def _readout_step(preset, model, images, K, cfw, grasp_batch, generator, device) -> StepFigures:
    cfg = dataclasses.replace(preset.grasp, batch_size=grasp_batch)
    top_down = torch.tensor([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], device=device)  # +z of the TCP points down
    window = top_down.expand(6, 7).clone()
    window[:, 2] += torch.linspace(0.06, 0.01, 6, device=device)  # the approach from above
    following = torch.cat([window[1:], top_down[None]])
    batch = {
        "images": images[:1, None].expand(grasp_batch, -1, -1, -1, -1),
        "K": K[:1, None].expand(grasp_batch, -1, -1, -1),
        "camera_from_world": cfw[:1, None].expand(grasp_batch, -1, -1, -1),
        "grasp": top_down.expand(grasp_batch, 7),
        "window": window.expand(grasp_batch, -1, -1),
        "window_next": following.expand(grasp_batch, -1, -1),
    }
    optimizer = grasp_optimizer(model, cfg)
    before = _snapshot(model.readout.parameters())
    seconds, gflop, loss, moved = _measured(
        device,
        lambda: grasp_step(model, optimizer, batch, cfg, generator, device)["loss"],
        lambda: _moved(before, model.readout.parameters()),
    )
    return StepFigures(
        "readout",
        f"{grasp_batch} x (1 + {cfg.negatives} poses, {cfg.perturbations} x 6 perturbations), 1 view",
        seconds,
        _peak_gib(device),
        gflop,
        moved,
        loss,
    )


def _policy_step(preset, model, images, K, cfw, candidates, compile, device, seed) -> StepFigures:
    n = min(candidates, preset.policy.candidates)
    with torch.no_grad():
        value_fn = observation_value_fn(model, images, K, cfw, compile=compile)
    pos, quat = uniform_poses(preset.policy.candidates, Workspace(), torch.Generator().manual_seed(seed))
    pos, quat = pos[:n].to(device).requires_grad_(True), quat[:n].to(device).requires_grad_(True)
    grads: list[torch.Tensor] = []

    def step() -> float:
        values = value_fn(pos, quat)
        grads.extend(torch.autograd.grad(values.sum(), (pos, quat)))
        return float(values.detach().mean())

    def gradients_ok() -> bool:
        return all(torch.isfinite(g).all() for g in grads) and any(bool(g.abs().sum() > 0) for g in grads)

    if compile:  # the first call compiles; the figures are of a compiled step, not of compiling
        step()
        grads.clear()
    seconds, gflop, loss, moved = _measured(device, step, gradients_ok)
    label = f"{n} of {preset.policy.candidates} candidates, 3 views summed" + (", compiled" if compile else "")
    return StepFigures("policy", label, seconds, _peak_gib(device), gflop, moved, loss)
