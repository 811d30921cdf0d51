"""Calibrated camera images for planning on a real robot: the policy's observation.

Calibration file (JSON), one entry per camera image:

    {"cameras": [
        {"image": "left.png", "width": 640, "height": 480,
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
         "world_to_camera": [[r00, r01, r02, t0], [r10, r11, r12, t1], [r20, r21, r22, t2], [0, 0, 0, 1]]},
        ...]}

Frames and units:
- Camera frame: OpenCV, +x right, +y down, +z forward (the optical axis); pixel (u, v) = K @ x_cam / z,
  with u along the image columns and v along the rows, the centre of pixel (row i, column j) at
  (u, v) = (j, i) (as `shared.geometry.camera`).
- World frame: the robot base / table frame, metres, z up; the grasp workspace lives in it.
- `world_to_camera` is the 4x4 rigid transform that maps world points into the camera frame
  (x_cam = R @ x_world + t), i.e. camera_from_world, the inverse of the camera's pose in the world.
  R must be a rotation (orthonormal within 1e-3, determinant +1) and the last row [0, 0, 0, 1].
- `K` is the 3x3 pinhole matrix of the image as stored (after any resizing), last row [0, 0, 1].
- `image` is matched to the given image files by file name (basename); `width` / `height` must
  equal that image's size in pixels, and all images of one observation must have the same size.

Images are read with OpenCV (PNG, JPEG, ...) and converted from BGR to RGB.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes, read_user_file
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.transforms import Pose

KEYS = ("image", "width", "height", "K", "world_to_camera")
ROTATION_TOLERANCE = 1e-3


@dataclass(frozen=True)
class CameraCalibration:
    image: str  # file name (basename) of the image this entry belongs to
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    world_to_camera: np.ndarray  # (4, 4), camera_from_world

    @staticmethod
    def from_geometry(image: str, intrinsics: CameraIntrinsics, world_from_camera: Pose) -> CameraCalibration:
        """An entry from `shared.geometry` objects (the camera's pose in the world)."""
        return CameraCalibration(
            image, intrinsics.width, intrinsics.height, intrinsics.K, world_from_camera.inverse().matrix()
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "image": self.image,
            "width": self.width,
            "height": self.height,
            "K": np.asarray(self.K, dtype=np.float64).tolist(),
            "world_to_camera": np.asarray(self.world_to_camera, dtype=np.float64).tolist(),
        }


@dataclass(frozen=True)
class Observation:
    """Calibrated views, all float32: images (V, 3, H, W) RGB in [0, 1], K (V, 3, 3),
    camera_from_world (V, 4, 4); `names` are the image file names in view order."""

    images: torch.Tensor
    K: torch.Tensor
    camera_from_world: torch.Tensor
    names: tuple[str, ...]

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[2])

    @property
    def width(self) -> int:
        return int(self.images.shape[3])


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    ok = (
        isinstance(value, list)
        and len(value) == shape[0]
        and all(isinstance(row, list) and len(row) == shape[1] for row in value)
        and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for row in value for x in row
        )
    )
    if not ok:
        raise UserError(f"{where} must be a {shape[0]}x{shape[1]} matrix of finite numbers (a list of rows)")
    return np.array(value, dtype=np.float64)


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"{where} must be a positive integer, got {value!r}")
    return value


def _parse_entry(entry: Any, index: int, path: Path) -> CameraCalibration:
    if not isinstance(entry, dict):
        raise UserError(f"{path}: cameras[{index}] must be an object with keys {', '.join(KEYS)}")
    name = entry.get("image")
    label = f"{path}: cameras[{index}]" + (f" ({name})" if isinstance(name, str) else "")
    missing = [k for k in KEYS if k not in entry]
    if missing:
        raise UserError(f"{label} is missing key(s) {', '.join(missing)}; each camera needs {', '.join(KEYS)}")
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise UserError(f"{label}: image must be a file name without folders, got {name!r}")
    width = _positive_int(entry["width"], f"{label} width")
    height = _positive_int(entry["height"], f"{label} height")
    K = _matrix(entry["K"], (3, 3), f"{label} K")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-9):
        raise UserError(f"{label}: the last row of K must be [0, 0, 1], got {K[2].tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
        raise UserError(f"{label}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    T = _matrix(entry["world_to_camera"], (4, 4), f"{label} world_to_camera")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0, atol=1e-9):
        raise UserError(f"{label}: the last row of world_to_camera must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        raise UserError(
            f"{label}: the rotation of world_to_camera is not orthonormal "
            f"(max |R R^T - I| = {error:.2g} > {ROTATION_TOLERANCE:g})"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_TOLERANCE:
        raise UserError(f"{label}: the rotation of world_to_camera has determinant {det:.4g}, not +1 (a reflection)")
    return CameraCalibration(name, width, height, K, T)


def load_calibration(path: Path) -> dict[str, CameraCalibration]:
    """The validated entries of a calibration file, by image file name."""
    path = Path(path)
    text = read_user_file(path, "calibration file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(
            f"calibration file {path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})"
        ) from None
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise UserError(f'{path}: expected an object with a list "cameras" (see shared.grasp.calibration)')
    entries: dict[str, CameraCalibration] = {}
    for i, raw in enumerate(data["cameras"]):
        entry = _parse_entry(raw, i, path)
        if entry.image in entries:
            raise UserError(f"{path}: more than one camera entry for image {entry.image}")
        entries[entry.image] = entry
    return entries


def save_calibration(path: Path, cameras: Sequence[CameraCalibration]) -> None:
    """Write a calibration file (atomically: a temporary file in the same folder, then os.replace)."""
    path = Path(path)
    text = json.dumps({"cameras": [c.to_json() for c in cameras]}, indent=2) + "\n"
    try:
        atomic_write_bytes(path, text.encode())
    except OSError as e:
        raise UserError(f"cannot write calibration file {path}: {e}".splitlines()[0]) from None


def _header_size(path: Path) -> tuple[int, int] | None:
    """An image's (width, height) from its header, nothing decoded; None where Pillow (matplotlib's
    image library) does not know the format, and OpenCV decides."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.size
    except Image.DecompressionBombError as e:
        raise UserError(f"image {path}: {e}".splitlines()[0]) from None
    except (OSError, ValueError, SyntaxError):
        return None


def _read_rgb(path: Path, width: int, height: int) -> np.ndarray:
    """The RGB image at `path`, which its calibration entry says is width x height pixels: a file
    whose header says otherwise is refused before it is decoded (a small file can claim any size)."""
    if not path.is_file():
        raise UserError(f"image not found: {path}")
    size = _header_size(path)
    if size is not None and size != (width, height):
        raise UserError(f"image {path} is {size[0]}x{size[1]} pixels but its calibration entry says {width}x{height}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UserError(f"cannot read image {path} (not an image file OpenCV can decode)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_observation(image_paths: Sequence[Path], calibration_path: Path) -> Observation:
    """Read calibrated views: the images in the given order, each with its calibration entry."""
    paths = [Path(p) for p in image_paths]
    if not paths:
        raise UserError("no images given; the observation needs at least one calibrated image")
    names = [p.name for p in paths]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise UserError(
            f"image file names must be unique (calibration entries are matched by name): {', '.join(duplicates)}"
        )
    entries = load_calibration(calibration_path)
    return observation_from(paths, entries, str(calibration_path))


def load_transforms_observation(transforms_path: Path) -> Observation:
    """Read calibrated views from a nerfstudio / instant-ngp transforms.json, all its frames in its
    order (the conventions converted: shared/dataset/transforms_json.py)."""
    from shared.dataset.transforms_json import read_transforms

    frames = read_transforms(transforms_path)
    entries = {f.image.name: CameraCalibration(f.image.name, f.width, f.height, f.K, f.world_to_camera) for f in frames}
    if len(entries) != len(frames):
        raise UserError(f"{transforms_path}: frames' image file names must be unique")
    return observation_from([f.image for f in frames], entries, str(transforms_path))


def observation_from(paths: Sequence[Path], entries: dict[str, CameraCalibration], source: str) -> Observation:
    """The images at `paths`, each with its entry (by file name) from the calibration `source`."""
    names = [p.name for p in paths]
    images: list[np.ndarray] = []
    Ks, extrinsics = [], []
    for path in paths:
        entry = entries.get(path.name)
        if entry is None:
            known = ", ".join(sorted(entries)) or "none"
            raise UserError(f"{source} has no camera entry for image {path.name} (entries: {known})")
        rgb = _read_rgb(path, entry.width, entry.height)
        h, w = rgb.shape[:2]
        if (w, h) != (entry.width, entry.height):
            raise UserError(
                f"image {path} is {w}x{h} pixels but its calibration entry says {entry.width}x{entry.height}"
            )
        if images and rgb.shape != images[0].shape:
            h0, w0 = images[0].shape[:2]
            raise UserError(f"images differ in size: {paths[0].name} is {w0}x{h0}, {path.name} is {w}x{h}")
        images.append(rgb)
        Ks.append(entry.K)
        extrinsics.append(entry.world_to_camera)
    stacked = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    return Observation(
        images=stacked.to(torch.float32) / 255.0,
        K=torch.from_numpy(np.stack(Ks)).to(torch.float32),
        camera_from_world=torch.from_numpy(np.stack(extrinsics)).to(torch.float32),
        names=tuple(names),
    )
