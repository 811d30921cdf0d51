"""Calibrated views as nerfstudio / instant-ngp `transforms.json`, both ways.

The convention (nerfstudio's `nerfstudio-data` format, which instant-ngp shares):

- `transform_matrix` per frame is the camera's pose in the world (camera-to-world, 4x4) in
  OpenGL camera axes: +x right, +y up, +z backwards (the camera looks along -z). Ours are OpenCV
  axes (+x right, +y down, +z forward), so `world_from_camera_gl = world_from_camera_cv @
  diag(1, -1, -1, 1)`: the same x, y and z negated.
- Intrinsics `fl_x`, `fl_y`, `cx`, `cy`, `w`, `h` in pixels, top level when all frames share them,
  else per frame. nerfstudio puts the centre of pixel (row i, column j) at (j + 0.5, i + 0.5);
  ours (shared.geometry.camera) at (j, i): so `cx = cx_ours + 0.5`, `cy = cy_ours + 0.5`.
- `camera_model`: "PINHOLE" (we have no distortion). Reading, PINHOLE and SIMPLE_PINHOLE are
  taken, and OPENCV with every distortion coefficient zero; anything else is refused, since our
  renderer and encoder assume a pinhole image.
- Depth: `depth_file_path` per frame, 16-bit PNG, and `depth_unit_scale_factor` (metres per unit:
  1e-4 here, as in the MCAP format's depth images), z along the optical axis.

Reading takes a file from anywhere (`fedgrasp plan --transforms`), so it reads only what lies in
the transforms.json's own folder (a `file_path` that is absolute, or leads out with `..` or a
symbolic link, is refused) and at most `MAX_FRAMES` frames of at most `MAX_FRAME_PIXELS` pixels,
`MAX_PIXELS` in all: `plan` stacks every frame into one float32 tensor (12 bytes a pixel), so the
caps bound that tensor at 768 MiB before any image is read.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.base.errors import UserError
from shared.base.files import read_user_file
from shared.dataset.format import DEPTH_SCALE

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: its own inverse
PIXEL_CENTRE = 0.5  # nerfstudio's pixel centres sit half a pixel from ours
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")
INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
DEPTH_UNIT_M = DEPTH_SCALE  # metres per depth unit, as in the MCAP format
MAX_FRAMES = 256  # views of one observation (the thesis's policies use 1 or 3)
MAX_FRAME_PIXELS = 4096 * 4096  # one image's width x height
MAX_PIXELS = 2**26  # all frames' pixels together: 768 MiB as plan's float32 RGB tensor
MAX_JSON_BYTES = 64 * 2**20  # the transforms.json itself (MAX_FRAMES frames take a few hundred kB)


@dataclass(frozen=True)
class Frame:
    """One calibrated image, in this project's conventions: K (3, 3) with pixel centres at
    integers, world_to_camera (4, 4) in OpenCV axes."""

    image: Path
    width: int
    height: int
    K: np.ndarray
    world_to_camera: np.ndarray
    depth: Path | None = None


def _intrinsics_json(K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    return {
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]) + PIXEL_CENTRE,
        "cy": float(K[1, 2]) + PIXEL_CENTRE,
        "w": int(width),
        "h": int(height),
    }


def transforms(frames: list[Frame], folder: Path) -> dict[str, Any]:
    """The transforms.json of `frames`, whose files lie under `folder` (paths written relative)."""
    if not frames:
        raise ValueError("no frames")
    per_frame = [_intrinsics_json(f.K, f.width, f.height) for f in frames]
    shared = all(p == per_frame[0] for p in per_frame)
    out: dict[str, Any] = {"camera_model": "PINHOLE", **(per_frame[0] if shared else {})}
    if any(f.depth is not None for f in frames):
        out["depth_unit_scale_factor"] = DEPTH_UNIT_M
    out["frames"] = []
    for f, intrinsics in zip(frames, per_frame, strict=True):
        world_from_camera = np.linalg.inv(f.world_to_camera) @ GL_FROM_CV
        entry: dict[str, Any] = {"file_path": f.image.relative_to(folder).as_posix()}
        if f.depth is not None:
            entry["depth_file_path"] = f.depth.relative_to(folder).as_posix()
        entry["transform_matrix"] = world_from_camera.tolist()
        out["frames"].append(entry if shared else {**entry, **intrinsics})
    return out


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _frame_intrinsics(meta: dict, frame: dict, label: str) -> tuple[np.ndarray, int, int]:
    get = lambda key: frame.get(key, meta.get(key))  # noqa: E731 (a frame's own value first)
    model = get("camera_model")
    if model is not None and model not in (*PINHOLE_MODELS, "OPENCV"):
        raise UserError(f"{label}: camera_model {model!r} is not a pinhole camera (PINHOLE or SIMPLE_PINHOLE)")
    distorted = [k for k in DISTORTION if get(k) not in (None, 0, 0.0)]
    if distorted:
        raise UserError(f"{label}: distortion {', '.join(distorted)} is not zero: undistort the images first")
    w, h = get("w"), get("h")
    if isinstance(w, bool) or not isinstance(w, int) or w < 1 or isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise UserError(f"{label}: missing intrinsics: w and h (image size in pixels) are required")
    fl_x, fl_y = get("fl_x"), get("fl_y")
    if fl_x is None and get("camera_angle_x") is not None:  # instant-ngp's field of view
        fl_x = 0.5 * w / math.tan(0.5 * _number(get("camera_angle_x"), f"{label} camera_angle_x"))
    if fl_y is None:
        fl_y = (
            fl_x if get("camera_angle_y") is None else 0.5 * h / math.tan(0.5 * _number(get("camera_angle_y"), label))
        )
    cx, cy = get("cx"), get("cy")
    if fl_x is None or cx is None or cy is None:
        missing = [k for k, v in (("fl_x", fl_x), ("cx", cx), ("cy", cy)) if v is None]
        raise UserError(f"{label}: missing intrinsics: {', '.join(missing)}")
    fx, fy = _number(fl_x, f"{label} fl_x"), _number(fl_y, f"{label} fl_y")
    if fx <= 0 or fy <= 0:
        raise UserError(f"{label}: focal lengths must be > 0")
    K = np.array(
        [
            [fx, 0.0, _number(cx, f"{label} cx") - PIXEL_CENTRE],
            [0.0, fy, _number(cy, f"{label} cy") - PIXEL_CENTRE],
            [0.0, 0.0, 1.0],
        ]
    )
    return K, w, h


def _pose(value: Any, label: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) in (3, 4) and all(isinstance(r, list) and len(r) == 4 for r in value)
    if not ok:
        raise UserError(f"{label}: transform_matrix must be a 4x4 (or 3x4) matrix, a list of rows")
    rows = [[_number(x, f"{label} transform_matrix") for x in r] for r in value]
    M = np.array(rows + ([[0.0, 0.0, 0.0, 1.0]] if len(rows) == 3 else []))
    R = M[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise UserError(f"{label}: transform_matrix's rotation is not a rotation (scaled or reflected)")
    return M


def inside(folder: Path, name: str, label: str) -> Path:
    """`name` (a frame's file path) resolved in `folder`; a one-line UserError if it leads out of it."""
    resolved = (folder / name).resolve()
    if Path(name).is_absolute() or not resolved.is_relative_to(folder.resolve()):
        raise UserError(f"{label}: {name[:200]!r} is not inside the transforms.json's folder {folder}")
    return resolved


def _read_meta(path: Path) -> dict:
    try:
        size = path.stat().st_size
    except OSError:
        size = 0  # read_user_file says why it cannot be read
    if size > MAX_JSON_BYTES:
        raise UserError(f"{path} is {size} bytes; a transforms.json of at most {MAX_JSON_BYTES} bytes is read")
    text = read_user_file(path, "transforms file")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(f"{path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise UserError(f'{path}: expected an object with a non-empty list "frames" (nerfstudio transforms.json)')
    if len(meta["frames"]) > MAX_FRAMES:
        raise UserError(f"{path} has {len(meta['frames'])} frames; at most {MAX_FRAMES} are read")
    return meta


def read_transforms(path: Path) -> list[Frame]:
    """The frames of a transforms.json, in its order, in this project's conventions (within the
    caps and the folder the module's docstring gives)."""
    path = Path(path)
    meta = _read_meta(path)
    frames: list[Frame] = []
    pixels = 0
    for i, frame in enumerate(meta["frames"]):
        label = f"{path}: frames[{i}]"
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise UserError(f"{label}: each frame needs a file_path and a transform_matrix")
        K, w, h = _frame_intrinsics(meta, frame, label)
        if w * h > MAX_FRAME_PIXELS:
            raise UserError(f"{label}: {w}x{h} pixels; at most {MAX_FRAME_PIXELS} a frame are read")
        pixels += w * h
        if pixels > MAX_PIXELS:
            raise UserError(f"{path}: its frames hold more than {MAX_PIXELS} pixels in all (read up to frames[{i}])")
        world_from_camera_cv = _pose(frame.get("transform_matrix"), label) @ GL_FROM_CV
        depth = frame.get("depth_file_path")
        frames.append(
            Frame(
                image=inside(path.parent, frame["file_path"], f"{label} file_path"),
                width=w,
                height=h,
                K=K,
                world_to_camera=np.linalg.inv(world_from_camera_cv),
                depth=inside(path.parent, depth, f"{label} depth_file_path") if isinstance(depth, str) else None,
            )
        )
    return frames


def export_scene(dataset: Path, scene: int, out: Path) -> int:
    """Write scene `scene` of an MCAP dataset as a nerfstudio folder: images/, depths/ and
    transforms.json. All or nothing: written beside `out`, then moved into place. Its views' count."""
    import shutil
    import tempfile

    from shared.dataset.codec import depth_to_units, encode_png
    from shared.dataset.reader import DatasetReader

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out} exists and is not an empty folder")
    reader = DatasetReader(dataset)
    try:
        if not 0 <= scene < len(reader):
            raise UserError(f"{dataset} has scenes 0..{len(reader) - 1}, not {scene}")
        views = reader.scene(scene).views
    finally:
        reader.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (work / "images").mkdir()
        (work / "depths").mkdir()
        frames = []
        for v, view in enumerate(views):
            image, depth = work / "images" / f"frame_{v:05d}.png", work / "depths" / f"frame_{v:05d}.png"
            image.write_bytes(encode_png(view.rgb))
            depth.write_bytes(encode_png(depth_to_units(view.depth)))
            K, w, h = view.intrinsics.K, view.intrinsics.width, view.intrinsics.height
            frames.append(Frame(image, w, h, K, view.world_from_camera.inverse().matrix(), depth))
        (work / "transforms.json").write_text(json.dumps(transforms(frames, work), indent=2) + "\n")
        if out.exists():
            out.rmdir()
        work.replace(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return len(frames)
