"""Decoding the messages raydata uses, whatever library decoded them.

Messages arrive as objects from ``rosbags`` (ROS 1 / ROS 2 dataclasses), ``mcap_ros2`` (namespaces),
``mcap_protobuf`` (Foxglove protobuf) or JSON (namespaces built from Foxglove JSON). The field names
differ (ROS 1 ``K`` vs ROS 2 ``k``, ``nanosec`` vs protobuf ``nanos`` vs JSON ``nsec``), so every
accessor here tries the known spellings; the records it returns are format-free.
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from converters.ros.sources import Message, TopicInfo
from raydata.errors import ConversionError
from raydata.geometry import Distortion, GeometryError, transform_from_xyz_quat
from raydata.tf_tree import TFBuffer

IMAGE, COMPRESSED, CAMERA_INFO, TF, JOINTS, POSE, SCALAR = (
    "image", "compressed_image", "camera_info", "tf", "joint_state", "pose", "scalar")

# Message type (``pkg/Name``, ROS 1 and ROS 2 spellings folded) -> kind.
_KINDS = {
    "sensor_msgs/Image": IMAGE, "foxglove.RawImage": IMAGE,
    "sensor_msgs/CompressedImage": COMPRESSED, "foxglove.CompressedImage": COMPRESSED,
    "sensor_msgs/CameraInfo": CAMERA_INFO, "foxglove.CameraCalibration": CAMERA_INFO,
    "tf2_msgs/TFMessage": TF, "tf/tfMessage": TF, "foxglove.FrameTransforms": TF,
    "foxglove.FrameTransform": TF, "geometry_msgs/TransformStamped": TF,
    "sensor_msgs/JointState": JOINTS, "foxglove.JointStates": JOINTS,
    "geometry_msgs/PoseStamped": POSE, "foxglove.PoseInFrame": POSE,
    "std_msgs/Float64": SCALAR, "std_msgs/Float32": SCALAR,
}


def normalise_type(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs/Image`` (ROS 2 and rosbags spell ROS 1 types so)."""
    return msgtype.replace("/msg/", "/")


def kind_of(msgtype: str) -> str | None:
    """What raydata does with a message type, or ``None`` for types it ignores."""
    return _KINDS.get(normalise_type(msgtype))


def topics_of(topics: list[TopicInfo], *kinds: str) -> list[str]:
    """The names of the topics whose messages are of one of ``kinds``, in the recording's order."""
    return [t.topic for t in topics if kind_of(t.msgtype) in kinds]


def _field(msg: Any, *names: str, default: Any = None) -> Any:
    """The first of ``names`` that ``msg`` has as an attribute. Every decoder yields attribute
    access (Foxglove JSON is parsed into namespaces by ``sources._json_decoder``), never dicts."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    return default


def _bytes(data: Any) -> np.ndarray:
    """Message byte payloads: bytes (mcap_ros2, protobuf), uint8 arrays (rosbags), base64 (JSON)."""
    if isinstance(data, str):
        data = base64.b64decode(data)
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).ravel()
    return np.frombuffer(bytes(data) if isinstance(data, (list, memoryview)) else data, dtype=np.uint8)


def time_ns(stamp: Any) -> int:
    """A ROS ``Time`` / protobuf ``Timestamp`` / JSON ``{sec, nsec}`` in integer nanoseconds."""
    sec = _field(stamp, "sec", "seconds", "secs", default=0)
    nsec = _field(stamp, "nanosec", "nanos", "nsec", "nsecs", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamp_ns(msg: Any) -> int:
    """The message's own time (header stamp / Foxglove ``timestamp``); 0 when it has none."""
    header = _field(msg, "header")
    stamp = _field(header, "stamp") if header is not None else _field(msg, "timestamp")
    return time_ns(stamp) if stamp is not None else 0


def frame_id(msg: Any) -> str:
    header = _field(msg, "header")
    return str(_field(header if header is not None else msg, "frame_id", default="") or "")


# -- images ----------------------------------------------------------------------------------------

# encoding -> (channels, dtype, cv2 conversion to RGB or None)
_RAW_ENCODINGS: dict[str, tuple[int, Any, int | None]] = {
    "rgb8": (3, np.uint8, None),
    "bgr8": (3, np.uint8, cv2.COLOR_BGR2RGB),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "8uc1": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "mono16": (1, np.uint16, cv2.COLOR_GRAY2RGB),
    "16uc1": (1, np.uint16, cv2.COLOR_GRAY2RGB),
}


Prepare = Callable[[np.ndarray], np.ndarray]


def _keep(image: np.ndarray) -> np.ndarray:
    return image


def decode_raw_image(msg: Any, where: str, prepare: Prepare = _keep) -> np.ndarray:
    """``sensor_msgs/Image`` / ``foxglove.RawImage`` -> ``(H, W, 3)`` uint8 RGB.

    Rows may be padded (``step > width * bytes_per_pixel``); 16-bit mono/depth keeps the high byte
    (``value >> 8``). ``prepare`` (e.g. crop + resize) runs on the decoded pixels before the colour
    conversion: it acts per channel, so the result is the same and the conversion touches fewer pixels.
    """
    encoding = str(_field(msg, "encoding", default="")).lower()
    if encoding not in _RAW_ENCODINGS:
        raise ConversionError(f"{where}: image encoding {encoding!r} is not supported; "
                              f"supported: {', '.join(sorted(_RAW_ENCODINGS))}")
    channels, dtype, code = _RAW_ENCODINGS[encoding]
    height, width = int(_field(msg, "height")), int(_field(msg, "width"))
    itemsize = np.dtype(dtype).itemsize
    step = int(_field(msg, "step", default=0)) or width * channels * itemsize
    data = _bytes(_field(msg, "data"))
    if step < width * channels * itemsize or data.size < step * height:
        raise ConversionError(f"{where}: {encoding} image {width}x{height} with step {step} needs "
                              f"{step * height} bytes, message has {data.size}")
    rows = data[: step * height].reshape(height, step)[:, : width * channels * itemsize]
    big_endian = bool(_field(msg, "is_bigendian", default=0))
    pixels = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big_endian else "<"))
    pixels = pixels.reshape(height, width, channels) if channels > 1 else pixels.reshape(height, width)
    if itemsize == 2:
        pixels = (pixels.astype(np.uint16) >> 8).astype(np.uint8)
    pixels = prepare(np.ascontiguousarray(pixels))
    return pixels if code is None else cv2.cvtColor(pixels, code)


def decode_compressed_image(msg: Any, where: str, prepare: Prepare = _keep) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` / ``foxglove.CompressedImage`` (JPEG, PNG) -> RGB uint8."""
    data = _bytes(_field(msg, "data"))
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        fmt = _field(msg, "format", default="?")
        raise ConversionError(f"{where}: cannot decode compressed image (format {fmt!r}, {data.size} bytes)")
    return cv2.cvtColor(prepare(image), cv2.COLOR_BGR2RGB)


def decode_image(kind: str, msg: Any, where: str, prepare: Prepare = _keep) -> np.ndarray:
    """Any image message -> RGB uint8; ``prepare`` sees the decoded pixels first (see :func:`decode_raw_image`)."""
    return decode_compressed_image(msg, where, prepare) if kind == COMPRESSED else decode_raw_image(msg, where, prepare)


# -- calibration, transforms, joints ----------------------------------------------------------------


@dataclass(frozen=True)
class CameraInfoRecord:
    """Intrinsics as published: ``K`` (3, 3) in pixels of a ``width x height`` image."""

    height: int
    width: int
    K: np.ndarray
    distortion: Distortion | None
    frame_id: str


def camera_info(msg: Any, where: str) -> CameraInfoRecord:
    """``sensor_msgs/CameraInfo`` / ``foxglove.CameraCalibration`` -> intrinsics record."""
    K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(-1)
    if K.size != 9 or not K.any():
        raise ConversionError(f"{where}: camera info has no intrinsic matrix K (got {K.tolist()})")
    try:
        distortion = Distortion.parse(str(_field(msg, "distortion_model", default="") or ""),
                                      np.asarray(_field(msg, "d", "D", default=[]), dtype=np.float64))
    except GeometryError as exc:
        raise ConversionError(f"{where}: {exc}") from None
    return CameraInfoRecord(int(_field(msg, "height")), int(_field(msg, "width")), K.reshape(3, 3),
                            distortion, frame_id(msg))


@dataclass(frozen=True)
class TransformRecord:
    """``parent_from_child`` (4, 4) at ``stamp`` ns, as TF publishes it."""

    parent: str
    child: str
    stamp: int
    parent_from_child: np.ndarray


def strip_frame(name: str) -> str:
    """TF frame ids sometimes carry a leading slash (tf1 style); tf2 treats them without."""
    return name.lstrip("/")


def _transform(xyz: Any, quat: Any) -> np.ndarray:
    return transform_from_xyz_quat(
        np.array([_field(xyz, "x", default=0.0), _field(xyz, "y", default=0.0), _field(xyz, "z", default=0.0)],
                 dtype=np.float64),
        np.array([_field(quat, "x", default=0.0), _field(quat, "y", default=0.0), _field(quat, "z", default=0.0),
                  _field(quat, "w", default=1.0)], dtype=np.float64))


def transforms(msg: Any, where: str) -> list[TransformRecord]:
    """TF messages (tf2 / tf1 / Foxglove, one or many transforms) -> transform records."""
    items = _field(msg, "transforms")
    items = list(items) if items is not None else [msg]
    out = []
    for item in items:
        inner = _field(item, "transform")
        try:
            if inner is not None:  # geometry_msgs/TransformStamped
                T = _transform(_field(inner, "translation"), _field(inner, "rotation"))
                parent, child, stamp = frame_id(item), _field(item, "child_frame_id"), header_stamp_ns(item)
            else:  # foxglove.FrameTransform
                T = _transform(_field(item, "translation"), _field(item, "rotation"))
                parent, child = _field(item, "parent_frame_id"), _field(item, "child_frame_id")
                stamp = header_stamp_ns(item)
        except GeometryError as exc:
            raise ConversionError(f"{where}: transform {_field(item, 'child_frame_id')}: {exc}") from None
        out.append(TransformRecord(strip_frame(str(parent)), strip_frame(str(child)), stamp, T))
    return out


def add_transforms(tf: TFBuffer, m: Message, where: str) -> None:
    """Every transform of the TF message ``m`` into ``tf``; those on ``/tf_static`` hold for all time.

    A transform without a stamp takes the message's log time.
    """
    static = m.topic.rstrip("/").endswith("tf_static")
    for tr in transforms(m.msg, where):
        tf.add(tr.parent, tr.child, tr.stamp or m.log_time, tr.parent_from_child, static=static)


@dataclass(frozen=True)
class JointSample:
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def joint_state(msg: Any) -> JointSample:
    """``sensor_msgs/JointState`` or ``foxglove.JointStates`` -> names and float64 vectors."""
    joints = _field(msg, "joints")
    if joints is not None:
        joints = list(joints)
        names = tuple(str(_field(j, "name")) for j in joints)
        vectors = [np.array([float(_field(j, f, default=0.0) or 0.0) for j in joints])
                   for f in ("position", "velocity", "effort")]
        return JointSample(names, *vectors)
    names = tuple(str(n) for n in _field(msg, "name", default=[]))

    def vec(field: str) -> np.ndarray:
        v = np.asarray(_field(msg, field, default=[]), dtype=np.float64).ravel()
        return v if v.size else np.zeros(len(names))

    return JointSample(names, vec("position"), vec("velocity"), vec("effort"))


def pose_vector(msg: Any) -> np.ndarray:
    """``PoseStamped`` / ``PoseInFrame`` -> ``(x, y, z, qx, qy, qz, qw)``."""
    pose = _field(msg, "pose")
    p, q = _field(pose, "position"), _field(pose, "orientation")
    return np.array([_field(p, k, default=0.0) for k in "xyz"] + [_field(q, k, default=0.0) for k in "xyzw"],
                    dtype=np.float64)


def scalar(msg: Any) -> float:
    return float(_field(msg, "data"))
