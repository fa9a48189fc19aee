"""Recipe files: what to take from a recording and how (YAML; schema in docs/convert.md).

A recipe is optional; without one, cameras are detected from the topics and extrinsics come from TF.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from raydata.errors import ConversionError
from raydata.geometry import GeometryError, transform_from_xyz_quat

SIGNAL_FIELDS = ("position", "velocity", "effort", "data", "pose")


@dataclass(frozen=True)
class Signal:
    """A low-dimensional stream: one field of a topic, optionally a subset of joints in a given order.

    ``field`` ``None`` takes the message type's own: ``position`` of a JointState, ``data`` of a
    Float32/64, ``pose`` of a PoseStamped.
    """

    topic: str
    field: str | None = None
    joints: tuple[str, ...] | None = None


@dataclass(frozen=True)
class CameraRecipe:
    """``extrinsics`` is ``parent_from_camera`` (camera = OpenCV optical frame) attached to ``parent``."""

    name: str
    topic: str
    camera_info: str | None = None
    frame_id: str | None = None
    calibration_file: Path | None = None
    calibration_camera: str | None = None
    ee_frame: str | None = None
    extrinsics_parent: str | None = None
    parent_from_camera: np.ndarray | None = None


@dataclass
class Recipe:
    cameras: list[CameraRecipe] = field(default_factory=list)
    world_frame: str | None = None
    fps: float | None = None
    reference_camera: str | None = None
    time_source: str = "header"
    sync_tolerance_ns: int | None = None
    action: list[Signal] = field(default_factory=list)
    state: dict[str, list[Signal]] = field(default_factory=dict)
    split_gap_ns: int | None = None
    task: str | None = None


_TOP_KEYS = {"cameras", "world_frame", "fps", "reference_camera", "time_source", "sync_tolerance_ms",
             "action", "state", "episodes", "task"}
_CAMERA_KEYS = {"topic", "camera_info", "frame_id", "calibration_file", "calibration_camera", "ee_frame", "extrinsics"}
_EPISODE_KEYS = {"split_gap_s"}


def _fail(path: Path, key: str, message: str) -> ConversionError:
    return ConversionError(f"{path}: recipe key {key}: {message}")


def _unknown(path: Path, key: str, given: dict[str, Any], known: set[str]) -> None:
    """A misspelt key would otherwise be silently ignored."""
    extra = set(map(str, given)) - known
    if extra:
        raise _fail(path, key, f"unknown keys {sorted(extra)}; known: {sorted(known)}")


def _mapping(path: Path, key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(path, key, f"expected a mapping, got {value!r}")
    return value


def _positive(path: Path, key: str, value: Any, *, zero_ok: bool = False) -> float | None:
    """A number from the recipe (``None`` when absent); units are the key's (``_s``, ``_ms``, Hz)."""
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not (number > 0 or (zero_ok and number == 0)):
        raise _fail(path, key, f"expected a {'non-negative' if zero_ok else 'positive'} number, got {value!r}")
    return number


def _signals(path: Path, key: str, value: Any) -> list[Signal]:
    items = value if isinstance(value, list) else [value]
    out = []
    for i, item in enumerate(items):
        where = f"{key}[{i}]"
        if isinstance(item, str):
            item = {"topic": item}
        if not isinstance(item, dict) or "topic" not in item:
            raise _fail(path, where, f"expected {{topic: ..., field: ..., joints: [...]}}, got {item!r}")
        fld = item.get("field")
        if fld is not None and fld not in SIGNAL_FIELDS:
            raise _fail(path, where, f"field {fld!r} is not one of {', '.join(SIGNAL_FIELDS)}")
        joints = item.get("joints")
        out.append(Signal(str(item["topic"]), fld, tuple(map(str, joints)) if joints else None))
    return out


def _camera(path: Path, name: str, spec: Any) -> CameraRecipe:
    if isinstance(spec, str):
        spec = {"topic": spec}
    if not isinstance(spec, dict) or "topic" not in spec:
        raise _fail(path, f"cameras.{name}", f"expected a mapping with 'topic', got {spec!r}")
    _unknown(path, f"cameras.{name}", spec, _CAMERA_KEYS)
    calib = spec.get("calibration_file")
    calib_path = None
    if calib is not None:
        calib_path = Path(calib)
        if not calib_path.is_absolute():
            calib_path = path.parent / calib_path
    parent = pose = None
    ext = spec.get("extrinsics")
    if ext is not None:
        try:
            parent = str(ext["parent"])
            pose = transform_from_xyz_quat(np.asarray(ext["xyz"], dtype=np.float64),
                                           np.asarray(ext["quat_xyzw"], dtype=np.float64))
        except (KeyError, TypeError, ValueError, GeometryError) as exc:
            raise _fail(path, f"cameras.{name}.extrinsics",
                        f"expected {{parent: frame, xyz: [x, y, z], quat_xyzw: [x, y, z, w]}} ({exc})") from None
    return CameraRecipe(name, str(spec["topic"]), spec.get("camera_info"), spec.get("frame_id"), calib_path,
                        spec.get("calibration_camera"), spec.get("ee_frame"), parent, pose)


def load_recipe(path: Path) -> Recipe:
    """Parse and check a recipe YAML. Raises ``ConversionError`` naming the file and key."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConversionError(f"{path}: cannot read recipe ({exc})") from None
    if not isinstance(data, dict):
        raise ConversionError(f"{path}: a recipe is a YAML mapping, got {type(data).__name__}")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConversionError(f"{path}: unknown recipe keys {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    cameras = [_camera(path, str(n), s) for n, s in _mapping(path, "cameras", data.get("cameras")).items()]
    time_source = data.get("time_source", "header")
    if time_source not in ("header", "log"):
        raise _fail(path, "time_source", f"expected 'header' or 'log', got {time_source!r}")
    fps = _positive(path, "fps", data.get("fps"))
    tol = _positive(path, "sync_tolerance_ms", data.get("sync_tolerance_ms"), zero_ok=True)
    episodes = _mapping(path, "episodes", data.get("episodes"))
    _unknown(path, "episodes", episodes, _EPISODE_KEYS)
    gap = _positive(path, "episodes.split_gap_s", episodes.get("split_gap_s"))
    state = {str(k): _signals(path, f"state.{k}", v) for k, v in _mapping(path, "state", data.get("state")).items()}
    recipe = Recipe(
        cameras=cameras, world_frame=data.get("world_frame"), fps=fps, reference_camera=data.get("reference_camera"),
        time_source=time_source, sync_tolerance_ns=int(tol * 1e6) if tol is not None else None,
        action=_signals(path, "action", data["action"]) if data.get("action") else [],
        state=state, split_gap_ns=int(gap * 1e9) if gap else None, task=data.get("task"))
    if recipe.reference_camera and recipe.reference_camera not in {c.name for c in cameras}:
        raise _fail(path, "reference_camera", f"{recipe.reference_camera!r} is not among cameras {[c.name for c in cameras]}")
    return recipe
