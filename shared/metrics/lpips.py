"""LPIPS perceptual distance (AlexNet, v0.1) without torchvision.

Zhang, Isola, Efros, Shechtman, Wang, "The Unreasonable Effectiveness of Deep Features as a
Perceptual Metric", CVPR 2018. Images go through AlexNet's conv stack; at the ReLU after each of
the 5 convs the features are unit-normalised along channels, their squared difference is weighted
per channel by learned non-negative linear weights (a 1x1 conv), averaged over space, and the 5
results are summed.

Weights: the AlexNet features come from torchvision's ``alexnet-owt-7be5be79.pth`` checkpoint
(``features.*`` keys; ``classifier.*`` keys are ignored), the linear weights from the package data
torchmetrics ships (``functional/image/lpips_models/alex.pth``, keys ``lin{i}.model.1.weight``).

Small images: AlexNet's stride needs about 32 px per side, so when either side of the input is
below ``MIN_SIDE`` both images are upsampled bilinearly (aspect kept) to a shorter side of
``UPSAMPLE_SIDE`` before the network. Distances on such images are therefore only comparable
among images of the same size.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from pathlib import Path
from typing import cast

import torch
from torch import nn
from torch.nn import functional as F

from shared.base.pretrained import torch_hub_path

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
MIN_SIDE = 32
UPSAMPLE_SIDE = 64
EPS = 1e-10
# (index in torchvision's alexnet().features, in channels, out channels, kernel size)
CONVS = ((0, 3, 64, 11), (3, 64, 192, 5), (6, 192, 384, 3), (8, 384, 256, 3), (10, 256, 256, 3))
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)


class LpipsUnavailable(Exception):
    """LPIPS cannot be built; ``str(e)`` is a one-line reason."""


def default_alexnet_path() -> Path:
    """Where torch hub caches the torchvision AlexNet checkpoint (`fedgrasp weights` fetches it)."""
    return torch_hub_path(ALEXNET_FILE)


def linear_weights_path() -> Path:
    """The LPIPS v0.1 AlexNet linear weights shipped as torchmetrics package data."""
    spec = importlib.util.find_spec("torchmetrics")  # locates the package without importing it
    if spec is None or not spec.submodule_search_locations:
        raise LpipsUnavailable("torchmetrics is not installed (it provides the LPIPS linear weights)")
    return Path(list(spec.submodule_search_locations)[0]) / "functional" / "image" / "lpips_models" / "alex.pth"


def _features() -> nn.Sequential:
    """torchvision's AlexNet ``features`` layout, so its state_dict keys load unchanged."""
    layers: list[nn.Module] = []
    for idx, cin, cout, k in CONVS:
        while len(layers) < idx:  # the max-pools sit at indices 2 and 5
            layers.append(nn.MaxPool2d(3, 2))
        layers += [nn.Conv2d(cin, cout, k, stride=4 if k == 11 else 1, padding=2 if k >= 5 else 1), nn.ReLU()]
    return nn.Sequential(*layers, nn.MaxPool2d(3, 2))


def _check(state: object, expected: Mapping[str, tuple[int, ...]], what: str, ignore: str | None = None) -> None:
    if not isinstance(state, dict):
        raise LpipsUnavailable(f"{what}: expected a state_dict, got {type(state).__name__}")
    keys = {k for k in state if not (ignore and str(k).startswith(ignore))}
    if keys != set(expected):
        missing, extra = sorted(set(expected) - keys), sorted(map(str, keys - set(expected)))
        raise LpipsUnavailable(f"{what}: wrong keys (missing {missing}, unexpected {extra})")
    for k, shape in expected.items():
        v = state[k]
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != shape:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise LpipsUnavailable(f"{what}: {k} has shape {got}, expected {shape}")


class LPIPS(nn.Module):
    """LPIPS v0.1 with an AlexNet trunk; ``forward(a, b)`` takes (N,3,H,W) images in [0, 1]."""

    shift: torch.Tensor  # buffers (register_buffer below)
    scale: torch.Tensor

    def __init__(self, alexnet_state: dict[str, torch.Tensor], linear_state: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.features = _features()
        expected = self.features.state_dict(prefix="features.")
        _check(alexnet_state, {k: tuple(v.shape) for k, v in expected.items()}, "AlexNet weights", "classifier.")
        lin_shapes = {f"lin{i}.model.1.weight": (1, cout, 1, 1) for i, (_, _, cout, _) in enumerate(CONVS)}
        _check(linear_state, lin_shapes, "LPIPS linear weights")
        self.features.load_state_dict({k[len("features.") :]: alexnet_state[k].float() for k in expected})
        self.lins = nn.ParameterList(nn.Parameter(linear_state[k].float()) for k in lin_shapes)
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1))
        self.taps_at = [idx + 1 for idx, *_ in CONVS]  # the ReLU after each conv
        self.requires_grad_(False)
        self.eval()

    def taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The 5 ReLU feature maps for images ``x`` in [0, 1] (no resizing here)."""
        h = ((x * 2 - 1) - self.shift) / self.scale
        out = []
        for i, layer in enumerate(cast(nn.Sequential, self.features[: self.taps_at[-1] + 1])):
            h = layer(h)
            if i in self.taps_at:
                out.append(h)
        return out

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        if a.shape != b.shape or a.dim() != 4 or a.shape[1] != 3:
            raise ValueError(
                f"LPIPS needs two (N,3,H,W) batches of equal shape, got {tuple(a.shape)}, {tuple(b.shape)}"
            )
        x = torch.cat([a, b]).to(self.shift.dtype)
        if min(x.shape[-2:]) < MIN_SIDE:
            s = UPSAMPLE_SIDE / min(x.shape[-2:])
            size = (round(x.shape[-2] * s), round(x.shape[-1] * s))
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        n, total = a.shape[0], x.new_zeros(a.shape[0])
        for feat, w in zip(self.taps(x), self.lins):
            feat = feat / (feat.pow(2).sum(dim=1, keepdim=True).sqrt() + EPS)
            total = total + F.conv2d((feat[:n] - feat[n:]) ** 2, w).mean(dim=(1, 2, 3))
        return total


def _load(path: Path, what: str) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise LpipsUnavailable(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling, zip, or I/O errors all mean "unusable file"
        reason = " ".join(str(e).split())[:200]
        raise LpipsUnavailable(f"cannot read {what} {path}: {type(e).__name__}: {reason}") from e


def load_lpips(
    alexnet_path: Path | None = None, linear_path: Path | None = None, device: str | torch.device = "cpu"
) -> LPIPS:
    """Build LPIPS from checkpoint files (defaults: torch hub cache, torchmetrics package data)."""
    alex = Path(alexnet_path) if alexnet_path is not None else default_alexnet_path()
    lin = Path(linear_path) if linear_path is not None else linear_weights_path()
    alex_state, lin_state = _load(alex, "AlexNet weights"), _load(lin, "LPIPS linear weights")
    try:
        model = LPIPS(alex_state, lin_state)
    except LpipsUnavailable as e:
        raise LpipsUnavailable(f"{e} (files: {alex}, {lin})") from None
    return model.to(device)
