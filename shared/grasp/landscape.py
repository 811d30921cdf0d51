"""Grasp-value landscapes around a grasp (thesis figures 3.14 and 4.2).

The grasp is perturbed in its own frame along a pair of axes at a time: translations t_x, t_y,
t_z by up to ±5 cm and rotations r_x, r_y, r_z (rotation vectors about the gripper's axes) by up
to ±30°, and the value model is evaluated on the grid. The centre of every patch is the grasp.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shared.base.errors import UserError
from shared.grasp.poses import axis_angle_to_quat, quat_multiply, quat_to_matrix

AXES = ("t_x", "t_y", "t_z", "r_x", "r_y", "r_z")
PAIRS = tuple(itertools.combinations(AXES, 2))


def perturbed_grid(
    position: torch.Tensor,
    quaternion: torch.Tensor,
    a: str,
    b: str,
    resolution: int,
    translation: float,
    rotation: float,
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
    """Poses (R*R, 3), (R*R, 4) on the a-b grid (row = b, column = a) and the two axes' offsets."""
    ranges = {
        ax: np.linspace(
            -(translation if ax[0] == "t" else rotation), translation if ax[0] == "t" else rotation, resolution
        )
        for ax in (a, b)
    }
    ua, ub = np.meshgrid(ranges[a], ranges[b])
    t = torch.zeros(resolution * resolution, 3, dtype=position.dtype)
    r = torch.zeros_like(t)
    for axis, values in ((a, ua), (b, ub)):
        (t if axis[0] == "t" else r)[:, "xyz".index(axis[2])] = torch.as_tensor(values.reshape(-1), dtype=t.dtype)
    R = quat_to_matrix(quaternion)
    pos = position + t @ R.T  # offsets in the gripper frame
    quat = quat_multiply(quaternion.expand(len(r), 4), axis_angle_to_quat(r))
    return pos, quat, ranges[a], ranges[b]


def landscapes(
    value_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    position: torch.Tensor,
    quaternion: torch.Tensor,
    pairs=PAIRS,
    resolution: int = 21,
    translation: float = 0.05,
    rotation: float = math.radians(30),
) -> dict[tuple[str, str], dict]:
    """{(a, b): {"values": (R, R), "a": offsets, "b": offsets}} with value_fn(pos (n,3), quat (n,4)) -> (n,)."""
    out = {}
    with torch.no_grad():
        for a, b in pairs:
            pos, quat, ra, rb = perturbed_grid(position, quaternion, a, b, resolution, translation, rotation)
            out[(a, b)] = {
                "values": value_fn(pos, quat).reshape(resolution, resolution).cpu().numpy(),
                "a": ra,
                "b": rb,
            }
    return out


def scene_landscapes(
    model,
    reader,
    scene: int,
    object_index: int | None = None,
    pairs=PAIRS,
    resolution: int = 21,
) -> tuple[dict[tuple[str, str], dict], Any, int]:
    """The landscapes of a grasp model (shared.grasp.model.GraspValueModel) around a scene's first
    demonstration (of `object_index`, if given), seen from the scene's source views (its first
    three when none is labelled): (the landscapes, the demonstration, the views used).
    `reader` is a shared.dataset.DatasetReader; UserError for a scene or object it does not hold."""
    from shared.grasp.model import observation_value_fn
    from shared.nerf.data import view_tensors

    if not 0 <= scene < len(reader):
        raise UserError(f"--scene {scene}: {reader.path} has scenes 0..{len(reader) - 1}")
    device = next(model.parameters()).device
    roles = [v.get("label") for v in next(r for i, r in enumerate(reader.records()) if i == scene)["views"]]
    sources = [i for i, role in enumerate(roles) if role == "source"] or list(range(min(3, len(roles))))
    data = reader.scene(scene, views=sources)
    demos = [d for d in data.demos if object_index is None or d.object_index == object_index]
    if not demos:
        have = sorted({d.object_index for d in data.demos})
        raise UserError(f"scene {scene} has no demonstration of object {object_index}; demonstrated: {have}")
    if model.views == 3 and len(data.views) != 3:
        raise UserError(f"a 3-view model needs 3 views; scene {scene} has {len(data.views)}")
    views = {k: v.to(device) for k, v in view_tensors(data.views).items()}
    modes = [(m, m.training) for m in model.modules()]  # a frozen backbone stays in eval mode after
    model.eval()  # batch norm's running statistics stay the training's
    try:
        with torch.no_grad():  # the image features too: a trainable backbone builds no graph here
            value_fn = observation_value_fn(model, views["images"], views["K"], views["camera_from_world"])
            pos = torch.tensor(demos[0].grasp.position, dtype=torch.float32, device=device)
            quat = torch.tensor(demos[0].grasp.quaternion, dtype=torch.float32, device=device)
            return landscapes(value_fn, pos, quat, pairs, resolution), demos[0], len(data.views)
    finally:
        for module, training in modes:
            module.training = training


def landscape_image(grid: dict, scale: int = 8) -> np.ndarray:
    """One landscape as an RGB picture (uint8, HxWx3; viridis over its own range, the grasp at the
    centre marked red, each cell `scale` pixels; row 0 at the top is the largest b offset)."""
    from matplotlib import colormaps

    values = np.asarray(grid["values"], dtype=np.float64)[::-1]
    span = float(values.max() - values.min())
    rgb = colormaps["viridis"]((values - values.min()) / span if span > 0 else np.zeros_like(values))[..., :3]
    centre = values.shape[0] // 2, values.shape[1] // 2
    rgb[centre] = (1.0, 0.0, 0.0)
    return np.kron((rgb * 255).round().astype(np.uint8), np.ones((scale, scale, 1), dtype=np.uint8))


def save_landscapes(result: dict[tuple[str, str], dict], out_dir: Path, title: str) -> list[Path]:
    """One PNG heat map per pair plus `landscapes.png` with all of them; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.engine.plots import save_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    def draw(ax, a, b, grid):
        scale = [100.0 if x[0] == "t" else 180 / math.pi for x in (a, b)]
        extent = [grid["a"][0] * scale[0], grid["a"][-1] * scale[0], grid["b"][0] * scale[1], grid["b"][-1] * scale[1]]
        im = ax.imshow(grid["values"], origin="lower", extent=extent, aspect="auto", cmap="viridis")
        ax.set_xlabel(f"{a} ({'cm' if a[0] == 't' else 'deg'})")
        ax.set_ylabel(f"{b} ({'cm' if b[0] == 't' else 'deg'})")
        ax.plot([0], [0], "r+", markersize=10)
        return im

    for (a, b), grid in result.items():
        fig, ax = plt.subplots(figsize=(4, 3.4))
        fig.colorbar(draw(ax, a, b, grid), ax=ax, label="grasp value")
        ax.set_title(f"{title}: {a} / {b}", fontsize=9)
        paths.append(save_figure(fig, out_dir / f"landscape-{a}-{b}.png"))
    cols = 5
    rows = math.ceil(len(result) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax, ((a, b), grid) in zip(axes.flat, result.items()):
        draw(ax, a, b, grid)
    for ax in list(axes.flat)[len(result) :]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    paths.append(save_figure(fig, out_dir / "landscapes.png"))
    return paths
