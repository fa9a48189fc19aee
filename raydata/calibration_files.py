"""Camera calibration files in and out: ROS camera_info (YAML and INI), Kalibr camchain, OpenCV
FileStorage, easy_handeye, and raydata's own calibration YAML.

Every reader returns a list of :class:`CameraCalibration` in OpenCV conventions (K in pixels with
pixel centres at integer coordinates, ``cam_from_world`` 4x4 in metres, OpenCV camera axes).
:func:`load_calibration_file` detects the format from the content; :func:`save_calibration_file`
writes any of them.

raydata calibration YAML (``format: raydata``, version 1; documented in docs/calibrate.md)::

    raydata_calibration: 1
    cameras:
      front:                      # camera name
        height: 480               # image rows
        width: 640                # image columns
        K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        distortion: {model: plumb_bob, coeffs: [k1, k2, p1, p2, k3]}   # or null
        cam_from_world: 4x4 nested list or null   # static cameras (world = robot base by default)
        cam_from_ee: 4x4 nested list or null      # wrist cameras: cam_from_world(t) = cam_from_ee @ ee_from_world(t)
        extra: {world_frame: base, method: apriltag, reprojection_rms_px: 0.31, ...}

Frame conventions of the foreign formats:

* Kalibr ``T_cam_imu`` is ``cam_from_imu``; ``T_cn_cnm1`` is ``cam_n_from_cam_{n-1}``. With
  ``T_cam_imu`` the world is the IMU (``extra["world_frame"] = "imu"``), otherwise it is ``cam0``.
* easy_handeye's ``transformation`` is the pose of ``tracking_base_frame`` (assumed to be the camera's
  optical frame) in ``robot_effector_frame`` (eye-on-hand: ``ee_from_cam``) or in
  ``robot_base_frame`` (eye-on-base: ``world_from_cam``). It has no intrinsics, so ``K`` is ``None``.
* OpenCV stereo files (``M1 D1 M2 D2 R T``) give two cameras; ``R, T`` map camera-1 coordinates to
  camera 2 (``cam2_from_cam1``), and the world is camera 1.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from raydata.errors import CalibrationFileError, RaydataError
from raydata.geometry import (
    Distortion,
    GeometryError,
    invert_transform,
    transform_from_xyz_quat,
    validate_intrinsics,
    validate_transform,
    xyz_quat_from_transform,
)
from raydata.inputs import check_input, read_small, read_yaml
from raydata.jsonutil import plain

__all__ = [
    "FORMATS",
    "CameraCalibration",
    "detect_format",
    "load_calibration_file",
    "read_droid_calibration",
    "save_calibration_file",
]

PathLike = str | os.PathLike[str]


@dataclass
class CameraCalibration:
    """One camera's calibration.

    ``K`` is ``(3, 3)`` in pixels (``None`` only for hand-eye-only files such as easy_handeye);
    ``cam_from_world`` and ``cam_from_ee`` are ``(4, 4)`` rigid transforms in metres. ``extra``
    keeps format-specific fields (frame names, topics, residuals, provenance) as plain YAML types.
    """

    name: str
    height: int | None
    width: int | None
    K: np.ndarray | None
    distortion: Distortion | None = None
    cam_from_world: np.ndarray | None = None
    cam_from_ee: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            if self.K is not None:
                self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
                validate_intrinsics(self.K, f"camera {self.name} K")
            for attr in ("cam_from_world", "cam_from_ee"):
                value = getattr(self, attr)
                if value is not None:
                    value = np.asarray(value, dtype=np.float64).reshape(4, 4)
                    validate_transform(value, f"camera {self.name} {attr}", atol=1e-4)
                    setattr(self, attr, value)
        except (GeometryError, ValueError) as exc:
            raise CalibrationFileError(str(exc)) from None
        if self.height is not None:
            self.height = int(self.height)
        if self.width is not None:
            self.width = int(self.width)

    @property
    def distortion_model(self) -> str:
        return self.distortion.model if self.distortion else "none"

    @property
    def distortion_coeffs(self) -> list[float]:
        return list(self.distortion.coeffs) if self.distortion else []


# ---------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------


def _fail(path: PathLike, message: str) -> CalibrationFileError:
    return CalibrationFileError(f"{path}: {message}")


def _distortion(path: PathLike, model: str | None, coeffs: Any) -> Distortion | None:
    try:
        return Distortion.parse(model, coeffs)
    except GeometryError as exc:
        raise _fail(path, str(exc)) from None


def _calibration(path: PathLike, **kwargs: Any) -> CameraCalibration:
    try:
        return CameraCalibration(**kwargs)
    except CalibrationFileError as exc:
        raise _fail(path, str(exc)) from None


def _matrix(path: PathLike, value: Any, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise _fail(path, f"{what}: expected {shape[0]}x{shape[1]} numbers, got {value!r}") from None


def _k_from_params(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _flow(values: Any) -> str:
    return "[" + ", ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel()) + "]"


#: calibration YAMLs are a few kB (a Kalibr camchain with many cameras stays far below this)
MAX_CALIBRATION_BYTES = 1 << 20


def _read_yaml(path: PathLike) -> Any:
    """The one bounded YAML reader (:func:`raydata.inputs.read_yaml`), errors as calibration-file errors."""
    try:
        return read_yaml(path, MAX_CALIBRATION_BYTES, "calibration file")
    except RaydataError as exc:
        raise CalibrationFileError(str(exc)) from None


# ---------------------------------------------------------------------------------------------------
# ROS camera_info YAML and INI (camera_calibration_parsers)
# ---------------------------------------------------------------------------------------------------


def _ros_matrix(path: PathLike, data: dict[str, Any], key: str) -> np.ndarray | None:
    node = data.get(key)
    if node is None:
        return None
    if not isinstance(node, dict) or "data" not in node:
        raise _fail(path, f"{key}: expected {{rows, cols, data}}")
    values = np.asarray(node["data"], dtype=np.float64)
    rows, cols = int(node.get("rows", 1)), int(node.get("cols", values.size))
    if values.size != rows * cols:
        raise _fail(path, f"{key}: rows x cols = {rows}x{cols} but {values.size} values")
    return values.reshape(rows, cols)


def _read_ros_yaml(path: PathLike, data: dict[str, Any]) -> list[CameraCalibration]:
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in data:
            raise _fail(path, f"ROS camera_info YAML lacks {key!r}")
    K = _ros_matrix(path, data, "camera_matrix")
    D = _ros_matrix(path, data, "distortion_coefficients")
    extra: dict[str, Any] = {"format": "ros"}
    for key in ("rectification_matrix", "projection_matrix"):
        m = _ros_matrix(path, data, key)
        if m is not None:
            extra[key] = m.tolist()
    return [_calibration(
        path, name=str(data.get("camera_name") or Path(path).stem), height=data["image_height"],
        width=data["image_width"], K=K,
        distortion=_distortion(path, data.get("distortion_model", "plumb_bob"), D), extra=extra,
    )]


def _write_ros_yaml(path: PathLike, cameras: list[CameraCalibration]) -> None:
    cal = _single(path, cameras, "ROS camera_info YAML")
    K = _need_k(path, cal)
    coeffs = cal.distortion_coeffs or [0.0] * 5
    R = np.asarray(cal.extra.get("rectification_matrix", np.eye(3)), dtype=np.float64)
    P = np.asarray(cal.extra.get("projection_matrix", np.hstack([K, np.zeros((3, 1))])), dtype=np.float64)
    model = cal.distortion.model if cal.distortion else "plumb_bob"
    text = (
        f"image_width: {cal.width}\nimage_height: {cal.height}\ncamera_name: {cal.name}\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {_flow(K)}\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {len(coeffs)}\n  data: {_flow(coeffs)}\n"
        f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {_flow(R)}\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {_flow(P)}\n"
    )
    Path(path).write_text(text)


def _read_ros_ini(path: PathLike) -> list[CameraCalibration]:
    """camera_calibration_parsers' INI: ``[image] width/height`` then ``[name]`` with matrices."""
    sections: dict[str, dict[str, list[float]]] = {}
    section, key = None, None
    try:
        text = read_small(path, MAX_CALIBRATION_BYTES, "calibration file").decode()
    except RaydataError as exc:
        raise CalibrationFileError(str(exc)) from None
    except UnicodeDecodeError:
        raise _fail(path, "INI: not a text calibration file") from None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section, key = line.strip("[]").strip(), None
            sections[section] = {}
            continue
        if section is None:
            raise _fail(path, f"INI: value {line!r} before any [section]")
        try:
            numbers = [float(x) for x in line.split()]
        except ValueError:
            key = line.lower()
            sections[section][key] = []
            continue
        if key is None:
            raise _fail(path, f"INI: numbers {line!r} without a field name in [{section}]")
        sections[section][key].extend(numbers)
    image = sections.pop("image", None)
    if not image or not image.get("width") or not image.get("height"):
        raise _fail(path, "INI: missing [image] width/height")
    cameras = []
    for name, fields in sections.items():
        if "camera matrix" not in fields:
            raise _fail(path, f"INI: [{name}] lacks 'camera matrix'")
        extra: dict[str, Any] = {"format": "ros_ini"}
        if fields.get("rectification"):
            extra["rectification_matrix"] = _matrix(path, fields["rectification"], (3, 3), "rectification").tolist()
        if fields.get("projection"):
            extra["projection_matrix"] = _matrix(path, fields["projection"], (3, 4), "projection").tolist()
        coeffs = fields.get("distortion", [])
        cameras.append(_calibration(
            path, name=name, height=image["height"][0], width=image["width"][0],
            K=_matrix(path, fields["camera matrix"], (3, 3), f"[{name}] camera matrix"),
            distortion=_distortion(path, "rational_polynomial" if len(coeffs) == 8 else "plumb_bob", coeffs),
            extra=extra,
        ))
    if not cameras:
        raise _fail(path, "INI: no camera section")
    return cameras


def _write_ros_ini(path: PathLike, cameras: list[CameraCalibration]) -> None:
    cal = _single(path, cameras, "ROS INI")
    K = _need_k(path, cal)
    if cal.distortion and cal.distortion.model == "equidistant":
        raise _fail(path, "ROS INI cannot hold the equidistant (fisheye) model; write ROS YAML instead")
    R = np.asarray(cal.extra.get("rectification_matrix", np.eye(3)), dtype=np.float64)
    P = np.asarray(cal.extra.get("projection_matrix", np.hstack([K, np.zeros((3, 1))])), dtype=np.float64)

    def rows(m: np.ndarray) -> str:
        return "\n".join(" ".join(f"{v:.9g}" for v in row) for row in np.atleast_2d(m)) + "\n"

    text = (
        f"[image]\n\nwidth\n{cal.width}\n\nheight\n{cal.height}\n\n[{cal.name}]\n\n"
        f"camera matrix\n{rows(K)}\ndistortion\n{rows(np.asarray(cal.distortion_coeffs or [0.0] * 5))}\n"
        f"rectification\n{rows(R)}\nprojection\n{rows(P)}"
    )
    Path(path).write_text(text)


# ---------------------------------------------------------------------------------------------------
# Kalibr camchain YAML
# ---------------------------------------------------------------------------------------------------

_KALIBR_DISTORTION = {"radtan": "plumb_bob", "equidistant": "equidistant", "none": None}
_KALIBR_CAM = re.compile(r"^cam(\d+)$")


def _is_kalibr(data: dict[str, Any]) -> bool:
    return any(_KALIBR_CAM.match(str(k)) and isinstance(v, dict) and "intrinsics" in v for k, v in data.items())


def _read_kalibr(path: PathLike, data: dict[str, Any]) -> list[CameraCalibration]:
    names = sorted((k for k in data if _KALIBR_CAM.match(str(k))), key=lambda k: int(k[3:]))
    with_imu = all("T_cam_imu" in data[n] for n in names)
    cameras: list[CameraCalibration] = []
    prev_from_world: np.ndarray | None = None
    for i, name in enumerate(names):
        cam = data[name]
        model = cam.get("camera_model", "pinhole")
        if model != "pinhole":
            raise _fail(path, f"{name}: Kalibr camera_model {model!r} is not supported (only pinhole)")
        dist_model = str(cam.get("distortion_model", "none"))
        if dist_model not in _KALIBR_DISTORTION:
            raise _fail(path, f"{name}: Kalibr distortion_model {dist_model!r} is not supported "
                              f"(expected one of {sorted(_KALIBR_DISTORTION)})")
        try:
            fu, fv, pu, pv = (float(x) for x in cam["intrinsics"])
            width, height = (int(x) for x in cam["resolution"])
        except (KeyError, TypeError, ValueError):
            raise _fail(path, f"{name}: expected intrinsics [fu, fv, pu, pv] and resolution [width, height]") from None
        extra: dict[str, Any] = {"format": "kalibr", "world_frame": "imu" if with_imu else names[0]}
        for key in ("rostopic", "timeshift_cam_imu", "cam_overlaps"):
            if key in cam:
                extra[key] = cam[key]
        if with_imu:
            cam_from_world = _matrix(path, cam["T_cam_imu"], (4, 4), f"{name}.T_cam_imu")
        elif i == 0:
            cam_from_world = np.eye(4)
        elif "T_cn_cnm1" in cam and prev_from_world is not None:
            cam_from_world = _matrix(path, cam["T_cn_cnm1"], (4, 4), f"{name}.T_cn_cnm1") @ prev_from_world
        else:
            cam_from_world = None
        prev_from_world = cam_from_world
        cameras.append(_calibration(
            path, name=name, height=height, width=width, K=_k_from_params(fu, fv, pu, pv),
            distortion=_distortion(path, _KALIBR_DISTORTION[dist_model], cam.get("distortion_coeffs")),
            cam_from_world=cam_from_world, extra=extra,
        ))
    return cameras


def _write_kalibr(path: PathLike, cameras: list[CameraCalibration]) -> None:
    out: dict[str, Any] = {}
    for i, cal in enumerate(cameras):
        K = _need_k(path, cal)
        if cal.distortion and cal.distortion.model == "rational_polynomial":
            raise _fail(path, f"{cal.name}: Kalibr has no rational_polynomial model")
        entry: dict[str, Any] = {}
        if cal.cam_from_world is not None and cal.extra.get("world_frame") == "imu":
            entry["T_cam_imu"] = cal.cam_from_world.tolist()
        previous = cameras[i - 1].cam_from_world if i > 0 else None
        if cal.cam_from_world is not None and previous is not None:
            entry["T_cn_cnm1"] = (cal.cam_from_world @ invert_transform(previous)).tolist()
        entry["cam_overlaps"] = plain(cal.extra.get("cam_overlaps", []))
        entry["camera_model"] = "pinhole"
        d = cal.distortion
        entry["distortion_coeffs"] = list(d.coeffs[:4]) if d else [0.0, 0.0, 0.0, 0.0]
        entry["distortion_model"] = {"plumb_bob": "radtan", "equidistant": "equidistant"}[d.model] if d else "radtan"
        if d and d.model == "plumb_bob" and len(d.coeffs) == 5 and d.coeffs[4] != 0.0:
            raise _fail(path, f"{cal.name}: Kalibr radtan has 4 coefficients but k3 = {d.coeffs[4]:g} is non-zero")
        entry["intrinsics"] = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
        entry["resolution"] = [cal.width, cal.height]
        if "rostopic" in cal.extra:
            entry["rostopic"] = cal.extra["rostopic"]
        if "timeshift_cam_imu" in cal.extra:
            entry["timeshift_cam_imu"] = float(cal.extra["timeshift_cam_imu"])
        out[f"cam{i}"] = entry
    Path(path).write_text(yaml.safe_dump(out, sort_keys=False, default_flow_style=None))


# ---------------------------------------------------------------------------------------------------
# OpenCV FileStorage (YAML or XML, e.g. from OpenCV's calibration sample or stereoCalibrate)
# ---------------------------------------------------------------------------------------------------

_CV_K = ("camera_matrix", "cameraMatrix", "K", "intrinsics", "M")
_CV_D = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion", "D")


def _cv_node(fs: cv2.FileStorage, names: tuple[str, ...]) -> np.ndarray | None:
    for name in names:
        node = fs.getNode(name)
        if node.empty() or node.isString():
            continue
        if node.isSeq():
            return np.array([node.at(i).real() for i in range(node.size())], dtype=np.float64)
        if node.isMap():
            try:
                value = node.mat()
            except cv2.error:  # a plain map, not an !!opencv-matrix
                value = None
            if value is not None:
                return np.asarray(value, dtype=np.float64)
        elif node.isReal() or node.isInt():
            return np.array([node.real()])
    return None


def _cv_int(fs: cv2.FileStorage, *names: str) -> int | None:
    for name in names:
        node = fs.getNode(name)
        if not node.empty() and (node.isInt() or node.isReal()):
            return int(node.real())
    return None


def _read_opencv(path: PathLike) -> list[CameraCalibration]:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise _fail(path, f"OpenCV FileStorage cannot parse it: {exc.err}") from None
    try:
        height = _cv_int(fs, "image_height", "height", "imageHeight")
        width = _cv_int(fs, "image_width", "width", "imageWidth")
        size = _cv_node(fs, ("image_size", "imageSize", "size"))
        if (height is None or width is None) and size is not None and size.size == 2:
            width, height = int(size.ravel()[0]), int(size.ravel()[1])
        model_node = fs.getNode("distortion_model")
        model = model_node.string() if not model_node.empty() and model_node.isString() else None
        if _cv_node(fs, ("M1",)) is not None:
            return _read_opencv_stereo(path, fs, height, width, model)
        K = _cv_node(fs, _CV_K)
        if K is None:
            raise _fail(path, f"OpenCV FileStorage has no camera matrix (looked for {', '.join(_CV_K)})")
        D = _cv_node(fs, _CV_D)
        name_node = fs.getNode("camera_name")
        name = name_node.string() if not name_node.empty() and name_node.isString() else Path(path).stem
        poses = {key: _cv_node(fs, (key,)) for key in ("cam_from_world", "cam_from_ee")}
        extra: dict[str, Any] = {"format": "opencv"}
        rms = fs.getNode("avg_reprojection_error")
        if not rms.empty() and rms.isReal():
            extra["reprojection_rms_px"] = rms.real()
    finally:
        fs.release()
    n = 0 if D is None else D.size
    return [_calibration(
        path, name=name, height=height, width=width, K=_matrix(path, K, (3, 3), "camera matrix"),
        distortion=_distortion(path, model or ("rational_polynomial" if n == 8 else "plumb_bob"), D),
        cam_from_world=poses["cam_from_world"], cam_from_ee=poses["cam_from_ee"], extra=extra,
    )]


def _read_opencv_stereo(
    path: PathLike, fs: cv2.FileStorage, height: int | None, width: int | None, model: str | None
) -> list[CameraCalibration]:
    R, T = _cv_node(fs, ("R",)), _cv_node(fs, ("T",))
    cam2_from_cam1 = None
    if R is not None and T is not None:
        cam2_from_cam1 = np.eye(4)
        cam2_from_cam1[:3, :3] = _matrix(path, R, (3, 3), "R")
        cam2_from_cam1[:3, 3] = _matrix(path, T, (1, 3), "T")[0]
    cameras = []
    for i, pose in ((1, np.eye(4)), (2, cam2_from_cam1)):
        K, D = _cv_node(fs, (f"M{i}",)), _cv_node(fs, (f"D{i}",))
        if K is None:
            raise _fail(path, f"OpenCV stereo file has M1 but no M{i}")
        n = 0 if D is None else D.size
        cameras.append(_calibration(
            path, name=f"cam{i}", height=height, width=width, K=_matrix(path, K, (3, 3), f"M{i}"),
            distortion=_distortion(path, model or ("rational_polynomial" if n == 8 else "plumb_bob"), D),
            cam_from_world=pose, extra={"format": "opencv", "world_frame": "cam1"},
        ))
    return cameras


def _write_opencv(path: PathLike, cameras: list[CameraCalibration]) -> None:
    cal = _single(path, cameras, "OpenCV FileStorage")
    K = _need_k(path, cal)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("camera_name", cal.name)
        if cal.width is not None and cal.height is not None:
            fs.write("image_width", int(cal.width))
            fs.write("image_height", int(cal.height))
        fs.write("camera_matrix", K)
        fs.write("distortion_model", cal.distortion_model)
        fs.write("distortion_coefficients", np.asarray(cal.distortion_coeffs or [0.0] * 5).reshape(1, -1))
        for key in ("cam_from_world", "cam_from_ee"):
            if getattr(cal, key) is not None:
                fs.write(key, getattr(cal, key))
        if "reprojection_rms_px" in cal.extra:
            fs.write("avg_reprojection_error", float(cal.extra["reprojection_rms_px"]))
    finally:
        fs.release()


# ---------------------------------------------------------------------------------------------------
# easy_handeye (ROS 1 ``parameters`` + ``transformation``; ROS 2 easy_handeye2 ``transform``)
# ---------------------------------------------------------------------------------------------------


def _is_easy_handeye(data: dict[str, Any]) -> bool:
    return ("transformation" in data or "transform" in data) and ("parameters" in data or "eye_on_hand" in data)


def _read_easy_handeye(path: PathLike, data: dict[str, Any]) -> list[CameraCalibration]:
    params = dict(data.get("parameters") or {})
    if "eye_on_hand" in data:
        params.setdefault("eye_on_hand", data["eye_on_hand"])
    if "calibration_type" in params:  # easy_handeye2
        params.setdefault("eye_on_hand", params["calibration_type"] == "eye_in_hand")
    if "eye_on_hand" not in params:
        raise _fail(path, "easy_handeye YAML lacks eye_on_hand / calibration_type")
    try:
        if "transformation" in data:
            t = data["transformation"]
            xyz, quat = [t["x"], t["y"], t["z"]], [t["qx"], t["qy"], t["qz"], t["qw"]]
        else:
            t = data["transform"]
            xyz = [t["translation"][k] for k in "xyz"]
            quat = [t["rotation"][k] for k in "xyzw"]
        parent_from_cam = transform_from_xyz_quat(np.asarray(xyz, float), np.asarray(quat, float))
    except (KeyError, TypeError) as exc:
        raise _fail(path, f"easy_handeye transformation is missing {exc}") from None
    except GeometryError as exc:
        raise _fail(path, str(exc)) from None
    cam_from_parent = invert_transform(parent_from_cam)
    eye_on_hand = bool(params["eye_on_hand"])
    extra = {"format": "easy_handeye", **plain(params)}
    if not eye_on_hand:
        extra["world_frame"] = params.get("robot_base_frame")
    name = str(params.get("tracking_base_frame") or params.get("name") or Path(path).stem)
    return [_calibration(
        path, name=name, height=None, width=None, K=None,
        cam_from_ee=cam_from_parent if eye_on_hand else None,
        cam_from_world=None if eye_on_hand else cam_from_parent, extra=extra,
    )]


def _write_easy_handeye(path: PathLike, cameras: list[CameraCalibration]) -> None:
    cal = _single(path, cameras, "easy_handeye YAML")
    eye_on_hand = cal.cam_from_ee is not None
    cam_from_parent = cal.cam_from_ee if eye_on_hand else cal.cam_from_world
    if cam_from_parent is None:
        raise _fail(path, f"camera {cal.name}: easy_handeye needs cam_from_ee or cam_from_world")
    xyz, quat = xyz_quat_from_transform(invert_transform(cam_from_parent))
    params = {
        "eye_on_hand": eye_on_hand,
        "namespace": cal.extra.get("namespace", f"/{cal.name}_eye_{'on_hand' if eye_on_hand else 'on_base'}/"),
        "move_group_namespace": cal.extra.get("move_group_namespace", "/"),
        "move_group": cal.extra.get("move_group", "manipulator"),
        "robot_base_frame": cal.extra.get("robot_base_frame", cal.extra.get("world_frame") or "base_link"),
        "robot_effector_frame": cal.extra.get("robot_effector_frame", "tool0"),
        "tracking_base_frame": cal.extra.get("tracking_base_frame", cal.name),
        "tracking_marker_frame": cal.extra.get("tracking_marker_frame", "marker"),
    }
    out = {
        "eye_on_hand": eye_on_hand,
        "parameters": params,
        "transformation": dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), map(float, [*xyz, *quat]), strict=True)),
    }
    Path(path).write_text(yaml.safe_dump(out, sort_keys=False))


# ---------------------------------------------------------------------------------------------------
# raydata calibration YAML
# ---------------------------------------------------------------------------------------------------


def _read_raydata(path: PathLike, data: dict[str, Any]) -> list[CameraCalibration]:
    version = data.get("raydata_calibration")
    if version != 1:
        raise _fail(path, f"raydata_calibration version {version!r} is not supported (expected 1)")
    cams = data.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise _fail(path, "raydata calibration YAML needs a non-empty 'cameras' mapping")
    out = []
    for name, c in cams.items():
        if not isinstance(c, dict):
            raise _fail(path, f"camera {name}: expected a mapping")
        dist = c.get("distortion")
        if dist is not None and not isinstance(dist, dict):
            raise _fail(path, f"camera {name}: distortion must be {{model, coeffs}} or null")
        out.append(_calibration(
            path, name=str(name), height=c.get("height"), width=c.get("width"), K=c.get("K"),
            distortion=_distortion(path, dist.get("model"), dist.get("coeffs")) if dist else None,
            cam_from_world=c.get("cam_from_world"), cam_from_ee=c.get("cam_from_ee"),
            extra=dict(c.get("extra") or {}),
        ))
    return out


def _write_raydata(path: PathLike, cameras: list[CameraCalibration]) -> None:
    out: dict[str, Any] = {"raydata_calibration": 1, "cameras": {}}
    for cal in cameras:
        out["cameras"][cal.name] = {
            "height": cal.height,
            "width": cal.width,
            "K": None if cal.K is None else cal.K.tolist(),
            "distortion": cal.distortion.to_dict() if cal.distortion else None,
            "cam_from_world": None if cal.cam_from_world is None else cal.cam_from_world.tolist(),
            "cam_from_ee": None if cal.cam_from_ee is None else cal.cam_from_ee.tolist(),
            "extra": plain({k: v for k, v in cal.extra.items() if k != "format"}),
        }
    Path(path).write_text(yaml.safe_dump(out, sort_keys=False, default_flow_style=None))


# ---------------------------------------------------------------------------------------------------
# DROID calibration_info.json (droid/calibration/calibration_utils.py)
# ---------------------------------------------------------------------------------------------------
#
# ``{"<serial>_left": {"pose": [x, y, z, rx, ry, rz], "timestamp": unix_s}, ...}``. The pose is the
# camera's pose in its parent, ``parent_from_cam``, metres, OpenCV camera axes (it comes from
# cv2.calibrateHandEye on solvePnP board poses); the rotation is scipy ``Rotation.from_euler("xyz",
# [rx, ry, rz])``: extrinsic rotations about the fixed x, then y, then z axes, R = Rz(rz) Ry(ry) Rx(rx),
# radians. The parent is the robot base for the exterior cameras and the gripper flange for the
# hand camera (``_gripper_offset``); the file does not say which camera is the hand camera, so
# :func:`read_droid_calibration` takes its id, and :func:`load_calibration_file` reads every camera
# as an exterior one. No intrinsics (DROID takes them from the ZED SDK): ``K`` is ``None``.

DROID_EULER = "xyz"


def _is_droid(data: Any) -> bool:
    return (isinstance(data, dict) and bool(data)
            and all(isinstance(v,
                               dict) and isinstance(v.get("pose"),
                                                    list) and len(v["pose"]) == 6 for v in data.values()))


def read_droid_calibration(path: PathLike, hand_cameras: tuple[str, ...] | list[str] = ()) -> list[CameraCalibration]:
    """Cameras of a DROID ``calibration_info.json``; ids in ``hand_cameras`` (or starting with one of
    them, e.g. a serial for both ``<serial>_left`` and ``_right``) are wrist cameras (``cam_from_ee``)."""
    import json

    from scipy.spatial.transform import Rotation

    try:
        # bounded, and a FIFO refused: the file may come from a downloaded dataset
        data = json.loads(read_small(path, MAX_CALIBRATION_BYTES, "DROID calibration file"))
    except RaydataError as exc:
        raise CalibrationFileError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise _fail(path, f"not readable JSON ({exc})") from None
    if not _is_droid(data):
        raise _fail(path, 'not a DROID calibration file: expected {camera_id: {"pose": [x, y, z, rx, ry, rz]}}')
    out = []
    for name, entry in data.items():
        pose = np.asarray(entry["pose"], dtype=np.float64)
        if not np.all(np.isfinite(pose)):
            raise _fail(path, f"camera {name}: pose {entry['pose']} is not finite")
        parent_from_cam = np.eye(4)
        parent_from_cam[:3, :3] = Rotation.from_euler(DROID_EULER, pose[3:]).as_matrix()
        parent_from_cam[:3, 3] = pose[:3]
        hand = any(str(name).startswith(h) for h in hand_cameras)
        extra = {"format": "droid", "euler": "scipy xyz (extrinsic), radians", "pose": pose.tolist(),
                 "timestamp": entry.get("timestamp"), "parent": "gripper flange" if hand else "robot base"}
        if not hand:
            extra["world_frame"] = "base"
        cam_from_parent = invert_transform(parent_from_cam)
        out.append(_calibration(path, name=str(name), height=None, width=None, K=None,
                                cam_from_world=None if hand else cam_from_parent,
                                cam_from_ee=cam_from_parent if hand else None, extra=extra))
    return out


def _write_droid(path: PathLike, cameras: list[CameraCalibration]) -> None:
    import json

    from scipy.spatial.transform import Rotation

    data = {}
    for cal in cameras:
        cam_from_parent = cal.cam_from_ee if cal.cam_from_ee is not None else cal.cam_from_world
        if cam_from_parent is None:
            raise _fail(path, f"camera {cal.name}: DROID calibration needs cam_from_world or cam_from_ee")
        parent_from_cam = invert_transform(cam_from_parent)
        pose = list(parent_from_cam[:3, 3]) + list(Rotation.from_matrix(parent_from_cam[:3, :3]).as_euler(DROID_EULER))
        data[cal.name] = {"pose": [float(v) for v in pose], "timestamp": cal.extra.get("timestamp") or 0.0}
    Path(path).write_text(json.dumps(data))


# ---------------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------------


def _single(path: PathLike, cameras: list[CameraCalibration], what: str) -> CameraCalibration:
    if len(cameras) != 1:
        raise _fail(path, f"{what} holds one camera, got {len(cameras)} ({[c.name for c in cameras]}); "
                          "write one file per camera or use the raydata/kalibr format")
    return cameras[0]


def _need_k(path: PathLike, cal: CameraCalibration) -> np.ndarray:
    if cal.K is None or cal.height is None or cal.width is None:
        raise _fail(path, f"camera {cal.name}: this format needs K, height and width")
    return cal.K


_WRITERS: dict[str, Callable[[PathLike, list[CameraCalibration]], None]] = {
    "raydata": _write_raydata,
    "ros": _write_ros_yaml,
    "ros_ini": _write_ros_ini,
    "kalibr": _write_kalibr,
    "opencv": _write_opencv,
    "easy_handeye": _write_easy_handeye,
    "droid": _write_droid,
}
#: Format names accepted by :func:`save_calibration_file` and returned by :func:`detect_format`.
FORMATS = tuple(_WRITERS)


def _looks_like_opencv(path: PathLike) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096)
    return head.startswith(b"%YAML:1.0") or b"!!opencv-matrix" in head or head.lstrip().startswith(b"<?xml")


def detect_format(path: PathLike) -> str:
    """The format of a calibration file, one of :data:`FORMATS`, from its content."""
    try:
        check_input(path, directory_ok=False)  # a FIFO would block the readers below
    except RaydataError as exc:
        raise CalibrationFileError(str(exc)) from None
    if Path(path).suffix.lower() == ".ini":
        return "ros_ini"
    if Path(path).suffix.lower() == ".json":
        return "droid"
    if _looks_like_opencv(path):
        return "opencv"
    data = _read_yaml(path)
    return _detect_yaml(path, data)


def _detect_yaml(path: PathLike, data: Any) -> str:
    if isinstance(data, dict):
        if "raydata_calibration" in data:
            return "raydata"
        if "camera_matrix" in data and "image_width" in data:
            return "ros"
        if _is_kalibr(data):
            return "kalibr"
        if _is_easy_handeye(data):
            return "easy_handeye"
    keys = sorted(data)[:8] if isinstance(data, dict) else type(data).__name__
    raise _fail(path, f"not a known calibration file (keys {keys}); expected ROS camera_info YAML/INI, "
                      "Kalibr camchain, OpenCV FileStorage, easy_handeye or raydata calibration YAML")


def load_calibration_file(path: PathLike) -> list[CameraCalibration]:
    """Read any supported calibration file; the format is detected from the content."""
    fmt = detect_format(path)
    if fmt == "ros_ini":
        return _read_ros_ini(path)
    if fmt == "droid":
        return read_droid_calibration(path)
    if fmt == "opencv":
        return _read_opencv(path)
    data = _read_yaml(path)
    readers = {"raydata": _read_raydata, "ros": _read_ros_yaml, "kalibr": _read_kalibr,
               "easy_handeye": _read_easy_handeye}
    return readers[fmt](path, data)


def save_calibration_file(path: PathLike, cameras: list[CameraCalibration] | CameraCalibration,
                          format: str = "raydata") -> None:
    """Write ``cameras`` as ``format`` (one of :data:`FORMATS`; ROS, OpenCV and easy_handeye hold one)."""
    if format not in _WRITERS:
        raise CalibrationFileError(f"{path}: unknown calibration format {format!r}; expected one of {FORMATS}")
    cams = [cameras] if isinstance(cameras, CameraCalibration) else list(cameras)
    _WRITERS[format](path, cams)
