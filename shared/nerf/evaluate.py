"""Novel-view synthesis evaluation on the fixed test views of thesis table 3.2.

3-view models render each of the six target views from the three source views; 1-view
models from the one source view closest in direction to the target.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from shared.base.errors import UserError
from shared.dataset import DatasetReader, SceneData
from shared.metrics import psnr, ssim
from shared.nerf.data import view_tensors
from shared.nerf.model import MVNeRF
from shared.nerf.rays import pixel_grid, pixel_rays

log = logging.getLogger(__name__)


# Field rows (rays x samples x views) per call when rendering a full image. Each call's activations
# then stay near the cache (49k rows x 64 floats = 12.6 MB); measured at small, 1 view: 4096 rays
# a call (393k rows) took 8.2 s an image, 512 rays 4.5 s (tests/bench/bench_nvs.py).
FIELD_ROWS = 49_152


def ray_chunk(model: MVNeRF, views: int) -> int:
    """Rays per call of the field so that a call holds about FIELD_ROWS rows."""
    s = model.cfg.sampling
    return max(64, FIELD_ROWS // max(1, (s.coarse + s.fine) * views))


@torch.inference_mode()
def render_view(
    model: MVNeRF,
    sources,
    K: torch.Tensor,
    world_from_camera: torch.Tensor,
    height: int,
    width: int,
    chunk: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fine rendering of a full image: RGB (H, W, 3) in [0, 1] and depth (H, W) in metres, in
    chunks of `chunk` rays (default: `ray_chunk`)."""
    model.eval()
    chunk = chunk or ray_chunk(model, sources.num_views)
    uv = pixel_grid(height, width, device=K.device)
    rgb, depth = [], []
    for start in range(0, len(uv), chunk):
        o, d = pixel_rays(K[None], world_from_camera[None], uv[None, start : start + chunk])
        out = model.render_rays(sources, o, d, perturb=False).fine
        rgb.append(out.rgb[0])
        depth.append(out.depth[0])
    # a pixel a broken model renders as NaN (e.g. a backbone under heavy DP noise) is scored as black,
    # its depth as the far plane: a finite, bad score instead of a NaN mean (finite pixels are unchanged)
    s = model.cfg.sampling
    return (
        torch.cat(rgb).reshape(height, width, 3).nan_to_num(0.0, 0.0, 0.0).clamp(0, 1).cpu().numpy(),
        torch.cat(depth).reshape(height, width).nan_to_num(s.far, s.far, s.far).cpu().numpy(),
    )


def split_views(scene: SceneData) -> tuple[list[int], list[int]]:
    labels = [v["label"] for v in scene.record["views"]]
    sources = [i for i, label in enumerate(labels) if label == "source"]
    targets = [i for i, label in enumerate(labels) if label == "target"]
    if len(sources) != 3 or len(targets) != 6:
        raise UserError(
            "evaluation needs test-view datasets (scenarios render --test-views): 3 source and 6 target views"
        )
    return sources, targets


def nearest_source(scene: SceneData, sources: list[int], target: int) -> int:
    axis = lambda i: scene.views[i].world_from_camera.rotation[:, 2]  # noqa: E731
    return max(sources, key=lambda s: float(axis(s) @ axis(target)))


def side_by_side(render: np.ndarray, depth: np.ndarray, truth: np.ndarray, near: float, far: float) -> np.ndarray:
    d = np.clip((depth - near) / (far - near), 0, 1)
    depth_img = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    return np.concatenate(
        [(render * 255).round().astype(np.uint8), depth_img, (truth * 255).round().astype(np.uint8)], 1
    )


@dataclass
class ImageScore:
    scenario: str
    scene: int
    target: int
    psnr: float
    ssim: float
    lpips: float | None


def evaluate_dataset(
    model: MVNeRF,
    path: Path,
    views: int,
    device: torch.device,
    png_dir: Path | None,
    lpips_model=None,
    on_first: Callable[[str, np.ndarray], None] | None = None,
) -> list[ImageScore]:
    """Every target view of every scene of a `--test-views` dataset rendered and scored; each render
    beside its depth and the truth written to `png_dir` (if given); `on_first(scenario, image)` gets
    that picture of the dataset's first target (e.g. for TensorBoard)."""
    reader = DatasetReader(path)
    if not reader.info.get("test_views"):
        raise UserError(f"{path} was not rendered with --test-views; evaluation needs the table 3.2 views")
    model.eval()  # before the first encode: in training mode the encoder's BatchNorm would use and update batch statistics
    scores = []
    s = model.cfg.sampling
    for i in range(len(reader)):
        scene = reader.scene(i)
        sources, targets = split_views(scene)
        tensors = {k: v.to(device) for k, v in view_tensors(scene.views).items()}
        encoded = {}
        for t in targets:
            used = sources if views == 3 else [nearest_source(scene, sources, t)]
            key = tuple(used)
            if key not in encoded:
                idx = torch.tensor(used, device=device)
                encoded[key] = model.encode(
                    tensors["images"][idx][None], tensors["K"][idx][None], tensors["camera_from_world"][idx][None]
                )
            H, W = scene.views[t].rgb.shape[:2]
            rgb, depth = render_view(model, encoded[key], tensors["K"][t], tensors["world_from_camera"][t], H, W)
            truth = scene.views[t].rgb.astype(np.float64) / 255.0
            lp = None
            if lpips_model is not None:
                with torch.no_grad():
                    pair = [torch.from_numpy(x).permute(2, 0, 1)[None].float().to(device) for x in (rgb, truth)]
                    lp = float(lpips_model(*pair)[0])
            scores.append(
                ImageScore(scene.record["scenario"], i, t, psnr(rgb, truth), ssim(rgb.astype(np.float64), truth), lp)
            )
            if png_dir is not None or (on_first is not None and len(scores) == 1):
                png = side_by_side(rgb, depth, truth, s.near, s.far)
                if png_dir is not None:
                    cv2.imwrite(str(png_dir / f"{scene.record['scenario']}-scene{i:03d}-view{t}.png"), png[..., ::-1])
                if on_first is not None and len(scores) == 1:
                    on_first(scene.record["scenario"], png)
    reader.close()
    return scores


def summarise(scores: list[ImageScore], lpips_reason: str | None) -> dict:
    """{"scenarios": {name: {psnr, ssim, lpips, images}}, "mean": {...}} (mean over scenarios)."""
    per: dict[str, dict] = {}
    for name in dict.fromkeys(sc.scenario for sc in scores):
        group = [sc for sc in scores if sc.scenario == name]
        per[name] = {
            "psnr": float(np.mean([g.psnr for g in group])),
            "ssim": float(np.mean([g.ssim for g in group])),
            "lpips": None if lpips_reason else float(np.mean([g.lpips for g in group if g.lpips is not None])),
            "images": len(group),
        }
    keys = ("psnr", "ssim", "lpips")
    mean = {
        k: (None if per and per[next(iter(per))][k] is None else float(np.mean([v[k] for v in per.values()])))
        for k in keys
    }
    out = {"scenarios": per, "mean": mean}
    if lpips_reason:
        out["lpips_unavailable"] = lpips_reason
    return out
