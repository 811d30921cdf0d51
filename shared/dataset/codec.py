"""Conversions between the in-memory scene (`scene.py`) and Foxglove protobuf messages."""

from __future__ import annotations

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Pose_pb2 import Pose as PoseMsg
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf.timestamp_pb2 import Timestamp

from shared.dataset.format import DEPTH_SCALE, WORLD_FRAME
from shared.geometry import CameraIntrinsics, Pose

# Fast lossless PNG: zlib level 1 and no per-row adaptive filtering (libpng's filter search is
# most of the encoding time; rendered images barely grow without it, see tests/bench).
PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG; RGB input (H, W, 3) or single channel uint8 / uint16."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), PNG_FAST)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def decode_image(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags) if data else None
    except cv2.error:
        image = None
    if image is None:
        raise ValueError("image data cannot be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if image.ndim == 3 else image


def depth_to_units(depth_m: np.ndarray) -> np.ndarray:
    units = np.rint(np.asarray(depth_m, dtype=np.float32) * np.float32(1.0 / DEPTH_SCALE))
    return np.clip(units, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def units_to_depth(units: np.ndarray) -> np.ndarray:
    return (units.astype(np.float32) * np.float32(DEPTH_SCALE)).astype(np.float32)


def image_message(ns: int, frame: str, data: bytes, fmt: str = "png") -> CompressedImage:
    return CompressedImage(timestamp=timestamp(ns), frame_id=frame, data=data, format=fmt)


def calibration_message(ns: int, frame: str, intr: CameraIntrinsics) -> CameraCalibration:
    K = intr.K
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(
        timestamp=timestamp(ns),
        frame_id=frame,
        width=intr.width,
        height=intr.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=K.flatten().tolist(),
        R=np.eye(3).flatten().tolist(),
        P=P.flatten().tolist(),
    )


def intrinsics_from_calibration(msg: CameraCalibration) -> CameraIntrinsics:
    K = list(msg.K)
    return CameraIntrinsics(int(msg.width), int(msg.height), K[0], K[4], K[2], K[5])


def transform_message(ns: int, child: str, pose: Pose) -> FrameTransform:
    x, y, z = pose.position
    qx, qy, qz, qw = pose.quaternion
    msg = FrameTransform(timestamp=timestamp(ns), parent_frame_id=WORLD_FRAME, child_frame_id=child)
    msg.translation.x, msg.translation.y, msg.translation.z = float(x), float(y), float(z)
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = float(qx), float(qy), float(qz), float(qw)
    return msg


def pose_from_transform(msg: FrameTransform) -> Pose:
    t, r = msg.translation, msg.rotation
    return Pose.from_array(np.array([t.x, t.y, t.z, r.x, r.y, r.z, r.w]))


def _pose_msg(array7: np.ndarray) -> PoseMsg:
    msg = PoseMsg()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in array7[:3])
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (float(v) for v in array7[3:7])
    return msg


def _pose_array(msg: PoseMsg) -> np.ndarray:
    p, o = msg.position, msg.orientation
    return np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w])


def grasp_message(ns: int, pose: Pose) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(ns), frame_id=WORLD_FRAME, pose=_pose_msg(pose.as_array()))


def trajectory_message(ns: int, trajectory: np.ndarray) -> PosesInFrame:
    return PosesInFrame(timestamp=timestamp(ns), frame_id=WORLD_FRAME, poses=[_pose_msg(p) for p in trajectory])


def pose_from_message(msg: PoseInFrame) -> Pose:
    return Pose.from_array(_pose_array(msg.pose))


def trajectory_from_message(msg: PosesInFrame) -> np.ndarray:
    return np.stack([_pose_array(p) for p in msg.poses]) if msg.poses else np.zeros((0, 7))
