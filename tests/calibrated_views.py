"""A dataset scene's views as a user's own calibrated images: PNG files and a cameras JSON (the
input of `fedgrasp plan`)."""

from __future__ import annotations

from pathlib import Path

import cv2

from shared.dataset import DatasetReader
from shared.grasp.calibration import CameraCalibration, save_calibration


def calibrated_views(dataset: Path, scene: int, folder: Path) -> tuple[list[str], Path]:
    """(the `--image IMG ...` arguments, the calibration JSON) of scene `scene` of `dataset`."""
    views = DatasetReader(dataset).scene(scene).views
    images, cams = [], []
    for i, view in enumerate(views):
        path = folder / f"cam{i}.png"
        cv2.imwrite(str(path), cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
        images += ["--image", str(path)]
        cams.append(CameraCalibration.from_geometry(path.name, view.intrinsics, view.world_from_camera))
    save_calibration(folder / "cams.json", cams)
    return images, folder / "cams.json"
