"""Image quality metrics for novel-view synthesis: PSNR, SSIM (pixelNeRF's protocol), LPIPS."""

from __future__ import annotations

import numpy as np
from skimage.metrics import structural_similarity


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    """PSNR in dB of images in [0, 1] (L_max = 1, thesis eq. 3.26)."""
    mse = float(np.mean((np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """SSIM of (H, W, 3) images in [0, 1] with scikit-image's defaults, as pixelNeRF evaluates."""
    return float(structural_similarity(pred, target, channel_axis=-1, data_range=1.0))
