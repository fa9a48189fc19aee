"""Synthetic teleoperation recordings written with the formats' own libraries, with known ground truth.

Scene: world frame ``base``. A static ``front`` camera (PNG CompressedImage, TF on /tf_static) and a
``wrist`` camera (raw bgra8 Image with row padding) on an end effector that turns about z at a
constant rate while moving along x, published on /tf at 50 Hz; so slerp/lerp between TF samples is
exact and the wrist's cam_from_world at any time is known in closed form. A leader arm
(/leader/joint_states, /leader/gripper) and follower (/follower/joint_states) move as sines.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from raydata.geometry import invert_transform, make_transform, transform_from_xyz_quat, xyz_quat_from_transform

T0 = 1_700_000_000_000_000_000
H, W = 60, 80
K_FRONT = np.array([[70.0, 0, 39.5], [0, 72.0, 29.5], [0, 0, 1]])
K_WRIST = np.array([[60.0, 0, 41.0], [0, 60.0, 28.0], [0, 0, 1]])
D_WRIST = ("plumb_bob", [0.05, -0.01, 0.001, 0.0, 0.0])
BASE_FROM_FRONT = transform_from_xyz_quat(np.array([1.0, 0.2, 0.8]), np.array([0.62, -0.6, 0.34, -0.36]))
EE_FROM_WRIST = transform_from_xyz_quat(np.array([0.0, 0.05, 0.1]), np.array([0.0, 0.0, 0.0, 1.0]))
OMEGA = 0.8  # rad/s about z
SPEED = 0.1  # m/s along x
FPS = 10.0
N_IMAGES = 12
IMAGE_OFFSET_NS = 7_000_000  # images are not on TF sample times, so TF is interpolated
JOINTS = ("j1", "j2", "j3")
# The recipe of this scene: both cameras, leader joints + gripper as the action, two follower joints reordered.
RECIPE = """
world_frame: base
time_source: header
reference_camera: front
cameras:
  front: {topic: /front/image/compressed, camera_info: /front/camera_info}
  wrist: {topic: /wrist/image_raw}
action:
  - {topic: /leader/joint_states, field: position}
  - {topic: /leader/gripper, field: data}
state:
  follower: {topic: /follower/joint_states, field: position, joints: [j3, j1]}
"""


def base_from_ee(t_s: np.ndarray | float) -> np.ndarray:
    t = np.asarray(t_s, dtype=np.float64)
    c, s = np.cos(OMEGA * t), np.sin(OMEGA * t)
    R = np.zeros(t.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return make_transform(R, np.stack([0.3 + SPEED * t, 0 * t, 0.5 + 0 * t], axis=-1))


def wrist_cam_from_world(t_s: np.ndarray) -> np.ndarray:
    return invert_transform(base_from_ee(t_s) @ EE_FROM_WRIST)


def front_cam_from_world() -> np.ndarray:
    return invert_transform(BASE_FROM_FRONT)


def leader(t_s: np.ndarray) -> np.ndarray:
    t = np.asarray(t_s, dtype=np.float64)[..., None]
    return np.sin(t * np.array([1.0, 2.0, 0.5]))


def gripper(t_s: np.ndarray) -> np.ndarray:
    return 0.04 * (1 + np.sin(np.asarray(t_s, dtype=np.float64)))


def follower(t_s: np.ndarray) -> np.ndarray:
    return leader(np.asarray(t_s) - 0.05)


def image_times_ns() -> np.ndarray:
    return T0 + IMAGE_OFFSET_NS + (np.arange(N_IMAGES) * 1e9 / FPS).astype(np.int64)


def picture(cam: str, i: int) -> np.ndarray:
    """RGB test pattern: a colour ramp unique to the camera plus a frame-number block."""
    y, x = np.mgrid[0:H, 0:W]
    base = (60, 120, 200) if cam == "front" else (200, 90, 30)
    img = np.stack([(base[0] + x) % 256, (base[1] + y) % 256, np.full_like(x, base[2])], axis=-1).astype(np.uint8)
    img[20:40, 30:50] = (i * 20) % 256
    return img


@dataclass
class Event:
    """One message in neutral form; ``kind`` picks the builder of each format."""

    topic: str
    kind: str
    t_ns: int
    data: dict[str, Any]


def scene_events(*, include: set[str] | None = None, camera_info_size: tuple[int, int] = (H, W),
                 swap_stamps: bool = False, wrist_encoding: str = "bgra8",
                 wrist_distortion: tuple[str, list[float]] = D_WRIST) -> list[Event]:
    """The recording as time-ordered events (``include`` limits the kinds; bad-input knobs too)."""
    ev: list[Event] = []
    for t in range(T0, T0 + int(1.3e9), 20_000_000):  # TF and joints at 50 Hz
        ts = (t - T0) / 1e9
        ev.append(Event("/tf", "tf", t, {"transforms": [("base", "ee", t, base_from_ee(ts))]}))
        ev.append(Event("/leader/joint_states", "joints", t, {"names": JOINTS, "position": leader(ts)}))
        ev.append(Event("/follower/joint_states", "joints", t + 1000,
                        {"names": JOINTS, "position": follower((t + 1000 - T0) / 1e9)}))
        ev.append(Event("/leader/gripper", "float", t, {"value": float(gripper(ts))}))
    ev.append(Event("/tf_static", "tf", T0, {"transforms": [("base", "front_optical", T0, BASE_FROM_FRONT),
                                                             ("ee", "wrist_optical", T0, EE_FROM_WRIST)]}))
    for i, t in enumerate(image_times_ns()):
        stamp = int(t) if not (swap_stamps and i == 5) else int(t) - 300_000_000
        ev.append(Event("/front/image/compressed", "png", int(t),
                        {"frame_id": "front_optical", "stamp": stamp, "rgb": picture("front", i)}))
        ev.append(Event("/wrist/image_raw", "raw", int(t) + 2_000_000,
                        {"frame_id": "wrist_optical", "stamp": int(t) + 2_000_000, "rgb": picture("wrist", i),
                                                                         "encoding": wrist_encoding}))
        if i == 0:
            ev.append(Event("/front/camera_info", "info", int(t),
                            {"frame_id": "front_optical", "K": K_FRONT, "D": ("plumb_bob", [0.0] * 5),
                             "hw": camera_info_size}))
            ev.append(Event("/wrist/camera_info", "info", int(t),
                            {"frame_id": "wrist_optical", "K": K_WRIST, "D": wrist_distortion, "hw": (H, W)}))
    ev.sort(key=lambda e: e.t_ns)
    return [e for e in ev if include is None or e.kind in include]


def shifted(events: list[Event], dt_ns: int) -> list[Event]:
    """The same events ``dt_ns`` later (message and header times): a second take after a pause."""
    out = []
    for e in events:
        d = dict(e.data)
        if "stamp" in d:
            d["stamp"] += dt_ns
        if "transforms" in d:
            d["transforms"] = [(p, c, t + dt_ns, M) for p, c, t, M in d["transforms"]]
        out.append(Event(e.topic, e.kind, e.t_ns + dt_ns, d))
    return out


def gray(rgb: np.ndarray) -> np.ndarray:
    """The mono test pattern of a camera: its red channel."""
    return np.ascontiguousarray(rgb[..., 0])


def encode_raw(rgb: np.ndarray, encoding: str) -> tuple[bytes, int, int]:
    """``sensor_msgs/Image`` payload ``(data, step, is_bigendian)`` with 16 bytes of row padding.

    16-bit encodings hold ``gray * 256 + 77``: the low byte is noise the converter must discard;
    ``16UC1`` is written big-endian to exercise ``is_bigendian``.
    """
    big = 0
    if encoding == "bgra8":
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA)
    elif encoding == "bgr8":
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    elif encoding == "rgb8":
        pixels = rgb
    elif encoding == "mono8":
        pixels = gray(rgb)
    elif encoding in ("mono16", "16UC1"):
        big = int(encoding == "16UC1")
        pixels = (gray(rgb).astype(np.uint16) * 256 + 77).astype(">u2" if big else "<u2")
    else:
        raise ValueError(encoding)
    flat = np.ascontiguousarray(pixels).view(np.uint8).reshape(H, -1)
    step = flat.shape[1] + 16
    rows = np.zeros((H, step), np.uint8)
    rows[:, : flat.shape[1]] = flat
    return rows.tobytes(), step, big


def stored_rgb(rgb: np.ndarray, encoding: str) -> np.ndarray:
    """What the converter must store for an image sent in ``encoding`` (16 bit: the high byte)."""
    return np.repeat(gray(rgb)[..., None], 3, axis=-1) if encoding.startswith("mono") or encoding == "16UC1" else rgb


def png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


# -- ROS messages as rosbags objects (ROS 1 and ROS 2 typestores) -------------------------------------


def ros_message(ts: Any, e: Event, ros1: bool) -> tuple[str, Any]:
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]

    def header(stamp: int, frame: str, seq: bool = ros1) -> Any:
        kw = {"seq": 0} if seq else {}
        return T["std_msgs/msg/Header"](**kw, stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)

    d = e.data
    if e.kind == "tf":
        items = []
        for parent, child, stamp, M in d["transforms"]:
            xyz, q = xyz_quat_from_transform(M)
            items.append(T["geometry_msgs/msg/TransformStamped"](
                header=header(stamp, parent), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))))
        # ROS 1 recordings publish /tf with the old tf/tfMessage type (as real ROS 1 bags often do).
        msgtype = "tf/msg/tfMessage" if ros1 and e.topic == "/tf" else "tf2_msgs/msg/TFMessage"
        return msgtype, T[msgtype](transforms=items)
    if e.kind == "joints":
        n = len(d["names"])
        return "sensor_msgs/msg/JointState", T["sensor_msgs/msg/JointState"](
            header=header(e.t_ns, ""), name=list(d["names"]), position=np.asarray(d["position"], np.float64),
            velocity=np.zeros(n), effort=np.zeros(n))
    if e.kind == "float":
        return "std_msgs/msg/Float64", T["std_msgs/msg/Float64"](data=d["value"])
    if e.kind == "png":
        return "sensor_msgs/msg/CompressedImage", T["sensor_msgs/msg/CompressedImage"](
            header=header(d["stamp"], d["frame_id"]), format="png", data=np.frombuffer(png(d["rgb"]), np.uint8))
    if e.kind == "raw":
        data, step, big = encode_raw(d["rgb"], d["encoding"])
        return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
            header=header(d["stamp"], d["frame_id"]), height=H, width=W, encoding=d["encoding"], is_bigendian=big,
            step=step, data=np.frombuffer(data, np.uint8))
    if e.kind == "info":
        h, w = d["hw"]
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        mats = {"D": np.asarray(d["D"][1], np.float64), "K": d["K"].ravel().astype(np.float64),
                "R": np.eye(3).ravel(), "P": np.hstack([d["K"], np.zeros((3, 1))]).ravel()}
        if not ros1:
            mats = {k.lower(): v for k, v in mats.items()}
        return "sensor_msgs/msg/CameraInfo", T["sensor_msgs/msg/CameraInfo"](
            header=header(e.t_ns, d["frame_id"]), height=h, width=w, distortion_model=d["D"][0], **mats,
            binning_x=0, binning_y=0, roi=roi)
    raise ValueError(e.kind)


def _plain(obj: Any) -> Any:
    """rosbags message -> nested dicts as mcap_ros2's writer takes them."""
    if is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj) if not f.name.startswith("__")}
    if isinstance(obj, np.ndarray):
        return obj.tobytes() if obj.dtype == np.uint8 else obj.tolist()
    if isinstance(obj, list):
        return [_plain(x) for x in obj]
    return obj


def write_ros2_mcap(path: Path, events: list[Event], compression: str = "zstd") -> Path:
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    schemas: dict[str, Any] = {}
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType[compression.upper()])
        for e in events:
            msgtype, msg = ros_message(ts, e, ros1=False)
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            w.write_message(e.topic, schemas[msgtype], _plain(msg), log_time=e.t_ns, publish_time=e.t_ns)
        w.finish()
    return path


def ros1_typestore() -> Any:
    """Noetic's typestore plus the TF message types it lacks."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
        if name not in ts.fielddefs:
            ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", name))
    return ts


def write_ros1_mcap(path: Path, events: list[Event]) -> Path:
    """MCAP with ``ros1msg`` schemas (as written by ROS 1 tools), serialised by rosbags."""
    from mcap.writer import Writer

    ts = ros1_typestore()
    channels: dict[str, int] = {}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="raydata tests")
        for e in events:
            msgtype, msg = ros_message(ts, e, ros1=True)
            if e.topic not in channels:
                sid = w.register_schema(msgtype.replace("/msg/", "/"), "ros1msg",
                                        ts.generate_msgdef(msgtype)[0].encode())
                channels[e.topic] = w.register_channel(e.topic, "ros1", sid)
            w.add_message(channels[e.topic], e.t_ns, ts.serialize_ros1(msg, msgtype), e.t_ns)
        w.finish()
    return path


def _write_with_rosbags(writer: Any, ts: Any, events: list[Event], ros1: bool) -> None:
    """``events`` through an open rosbags bag writer (ROS 1 or ROS 2: the same interface)."""
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    conns: dict[str, Any] = {}
    for e in events:
        msgtype, msg = ros_message(ts, e, ros1=ros1)
        if e.topic not in conns:
            conns[e.topic] = writer.add_connection(e.topic, msgtype, typestore=ts)
        writer.write(conns[e.topic], e.t_ns, serialize(msg, msgtype))


def write_ros1_bag(path: Path, events: list[Event], compression: str | None = "lz4") -> Path:
    from rosbags.rosbag1 import Writer

    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    with w:
        _write_with_rosbags(w, ros1_typestore(), events, ros1=True)
    return path


def write_ros2_bag(path: Path, events: list[Event], storage: str = "sqlite3", zstd_chunks: bool = False) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    w = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    if zstd_chunks:  # MCAP storage only: its chunks zstd-compressed
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        _write_with_rosbags(w, get_typestore(Stores.ROS2_HUMBLE), events, ros1=False)
    return path


# -- Foxglove schemas ---------------------------------------------------------------------------------


def foxglove_message(e: Event) -> Any | None:
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp

    def stamp(t: int) -> Timestamp:
        return Timestamp(seconds=t // 10**9, nanos=t % 10**9)

    d = e.data
    if e.kind == "tf":
        out = FrameTransforms()
        for parent, child, t, M in d["transforms"]:
            xyz, q = xyz_quat_from_transform(M)
            tr = FrameTransform(timestamp=stamp(t), parent_frame_id=parent, child_frame_id=child)
            tr.translation.x, tr.translation.y, tr.translation.z = xyz
            tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = q
            out.transforms.append(tr)
        return out
    if e.kind == "png":
        return CompressedImage(timestamp=stamp(d["stamp"]), frame_id=d["frame_id"], format="png", data=png(d["rgb"]))
    if e.kind == "raw":
        data, step, _ = encode_raw(d["rgb"], d["encoding"])
        return RawImage(timestamp=stamp(d["stamp"]), frame_id=d["frame_id"], width=W, height=H, encoding=d["encoding"],
                        step=step, data=data)
    if e.kind == "info":
        h, w = d["hw"]
        return CameraCalibration(timestamp=stamp(e.t_ns), frame_id=d["frame_id"], width=w, height=h,
                                 distortion_model=d["D"][0], D=list(d["D"][1]), K=d["K"].ravel().tolist(),
                                 R=np.eye(3).ravel().tolist(), P=np.hstack([d["K"], np.zeros((3, 1))]).ravel().tolist())
    return None  # joints/gripper have no Foxglove twin used here


def write_foxglove_protobuf_mcap(path: Path, events: list[Event]) -> Path:
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as f, Writer(f) as w:
        for e in events:
            msg = foxglove_message(e)
            if msg is not None:
                w.write_message(e.topic, msg, log_time=e.t_ns, publish_time=e.t_ns)
    return path


def write_foxglove_json_mcap(path: Path, events: list[Event], message_encoding: str = "json") -> Path:
    """Foxglove JSON-schema channels: protobuf messages rendered as JSON with base64 bytes (under
    another ``message_encoding`` to stand for an encoding raydata has no decoder for)."""
    from google.protobuf.json_format import MessageToDict
    from mcap.writer import Writer

    channels: dict[str, int] = {}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        for e in events:
            msg = foxglove_message(e)
            if msg is None:
                continue
            body = MessageToDict(msg, preserving_proto_field_name=True)
            _json_timestamps(msg, body)
            if e.topic not in channels:
                sid = w.register_schema(msg.DESCRIPTOR.full_name, "jsonschema", b"{}")
                channels[e.topic] = w.register_channel(e.topic, message_encoding, sid)
            w.add_message(channels[e.topic], e.t_ns, json.dumps(body).encode(), e.t_ns)
        w.finish()
    return path


def _json_timestamps(msg: Any, body: dict[str, Any]) -> None:
    """Foxglove JSON spells time ``{sec, nsec}`` (protobuf's JSON mapping uses RFC 3339 strings).

    Bytes need no change: ``MessageToDict`` already writes them as base64, as Foxglove JSON does.
    """
    if "timestamp" in body:
        body["timestamp"] = {"sec": msg.timestamp.seconds, "nsec": msg.timestamp.nanos}
    for sub, item in zip(body.get("transforms", []), getattr(msg, "transforms", []), strict=True):
        _json_timestamps(item, sub)


WRITERS: dict[str, Callable[[Path, list[Event]], Path]] = {
    "ros2_mcap": write_ros2_mcap,
    "ros1_mcap": write_ros1_mcap,
    "ros1_bag": write_ros1_bag,
    "ros2_bag_sqlite3": lambda p, ev: write_ros2_bag(p, ev, "sqlite3"),
    "ros2_bag_mcap": lambda p, ev: write_ros2_bag(p, ev, "mcap"),
    "foxglove_protobuf": write_foxglove_protobuf_mcap,
    "foxglove_json": write_foxglove_json_mcap,
}
SUFFIX = {"ros2_mcap": ".mcap", "ros1_mcap": ".mcap", "ros1_bag": ".bag", "ros2_bag_sqlite3": "",
          "ros2_bag_mcap": "", "foxglove_protobuf": ".mcap", "foxglove_json": ".mcap"}


def write_recording(fmt: str, directory: Path, name: str = "rec", **scene: Any) -> Path:
    return WRITERS[fmt](Path(directory) / f"{name}{SUFFIX[fmt]}", scene_events(**scene))
