"""Recipe files: what to take from a recording and how (YAML; schema in docs/convert.md).

A recipe is optional; without one, cameras are detected from the topics and extrinsics come from TF.
Also here, because the converter and ``inspect`` both use them: which fields a signal may take per
message type, the default action/state topics, and the rule for names that become store arrays.

A recipe is untrusted input: it is read boundedly (:data:`MAX_RECIPE_BYTES`), parsed with
``yaml.SafeLoader`` only, its anchors/aliases may not expand past :data:`MAX_RECIPE_NODES` nodes,
and every value is checked for type, finiteness and range before use.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from converters.ros import messages as M
from raydata.errors import ConversionError, RaydataError
from raydata.geometry import GeometryError, transform_from_xyz_quat
from raydata.inputs import read_yaml
from raydata.sync import MAX_FPS

MAX_RECIPE_BYTES = 1 << 20  # recipes are a few hundred bytes; this is generous and still bounded
MAX_RECIPE_NODES = 100_000  # YAML nodes after expanding aliases ("billion laughs" stops here)
MAX_TOLERANCE_MS = 3_600_000.0  # an hour: more is a unit mistake
MAX_SPLIT_GAP_S = 1e6

# The fields a signal may name per message kind; the first is the type's default.
SIGNAL_FIELDS: dict[str, tuple[str, ...]] = {M.JOINTS: ("position", "velocity", "effort"), M.SCALAR: ("data",),
                                             M.POSE: ("pose",)}
ALL_SIGNAL_FIELDS = tuple(f for fields in SIGNAL_FIELDS.values() for f in fields)


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a camera or state group in a store (it becomes an array path
    component), or ``None``: empty, ``.``/``..``, a ``/`` or ``\\``, a leading ``__`` (zarr's), control characters."""
    if not isinstance(name, str) or not name:
        return "a name must be a non-empty string"
    if name in (".", ".."):
        return f"{name!r} is a path component"
    if "/" in name or "\\" in name:
        return "a name may not contain '/' or '\\'"
    if name.startswith("__"):
        return "names starting with '__' are reserved by zarr"
    if any(unicodedata.category(ch).startswith("C") for ch in name):
        return "a name may not contain control characters"
    if len(name) > 255:
        return "a name may be at most 255 characters"
    return None


def signal_key(topic: str) -> str:
    """The state key of an auto-detected signal topic: ``/follower/joint_states`` -> ``follower_joint_states``."""
    return topic.strip("/").replace("/", "_") or "signal"


def default_signal_topics(joint_topics: list[str]) -> tuple[str | None, list[str]]:
    """Without a recipe: the first JointState topic named like a command (leader/action/command)
    is the action, every other JointState topic is state. ``inspect``'s suggested recipe uses it too."""
    leader = [t for t in joint_topics if any(w in t.lower() for w in ("leader", "action", "command"))]
    return (leader[0] if leader else None), [t for t in joint_topics if t not in leader]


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
_SIGNAL_KEYS = {"topic", "field", "joints"}
_EPISODE_KEYS = {"split_gap_s"}


def _fail(path: Path, key: str, message: str) -> ConversionError:
    return ConversionError(f"{path}: recipe key {key}: {message}")


def _show(value: Any) -> str:
    """A value for an error message, cut short (a hostile recipe's value may be huge)."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _unknown(path: Path, key: str, given: dict[str, Any], known: set[str]) -> None:
    """A misspelt key would otherwise be silently ignored."""
    extra = set(map(str, given)) - known
    if extra:
        raise _fail(path, key, f"unknown keys {sorted(extra)}; known: {sorted(known)}")


def _mapping(path: Path, key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(path, key, f"expected a mapping, got {_show(value)}")
    return value


def _string(path: Path, key: str, value: Any) -> str | None:
    """A text value (``None`` when absent); numbers are taken as written (``task: 3``), lists and mappings
    are errors."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise _fail(path, key, f"expected a string, got {_show(value)}")
    return str(value)


def _name(path: Path, key: str, value: Any) -> str:
    text = _string(path, key, value) or ""
    problem = name_problem(text)
    if problem:
        raise _fail(path, key, f"{text!r} cannot name store arrays: {problem}")
    return text


def _positive(path: Path, key: str, value: Any, maximum: float, *, zero_ok: bool = False) -> float | None:
    """A finite number in ``(0, maximum]`` (``[0, ...]`` with ``zero_ok``); ``None`` when absent."""
    if value is None:
        return None
    number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    low_ok = number > 0 or (zero_ok and number == 0)
    if not (low_ok and number <= maximum):  # NaN fails both comparisons
        sign = "non-negative" if zero_ok else "positive"
        raise _fail(path, key, f"expected a {sign} number of at most {maximum:g}, got {_show(value)}")
    return number


def _signals(path: Path, key: str, value: Any) -> list[Signal]:
    items = value if isinstance(value, list) else [value]
    out = []
    for i, item in enumerate(items):
        where = f"{key}[{i}]" if isinstance(value, list) else key
        if isinstance(item, str):
            item = {"topic": item}
        if not isinstance(item, dict) or "topic" not in item:
            raise _fail(path, where, f"expected {{topic: ..., field: ..., joints: [...]}}, got {_show(item)}")
        _unknown(path, where, item, _SIGNAL_KEYS)
        fld = _string(path, f"{where}.field", item.get("field"))
        if fld is not None and fld not in ALL_SIGNAL_FIELDS:
            raise _fail(path, where, f"field {fld!r} is not one of {', '.join(ALL_SIGNAL_FIELDS)}")
        joints = item.get("joints")
        if joints is not None and (not isinstance(joints, list) or not all(isinstance(j, (str, int)) for j in joints)):
            raise _fail(path, f"{where}.joints", f"expected a list of joint names, got {_show(joints)}")
        out.append(Signal(_string(path, f"{where}.topic", item["topic"]) or "", fld,
                          tuple(map(str, joints)) if joints else None))
    return out


def _vector(path: Path, key: str, value: Any, n: int) -> np.ndarray:
    if (not isinstance(value, list) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise _fail(path, key, f"expected a list of {n} numbers, got {_show(value)}")
    out = np.asarray(value, dtype=np.float64)
    if not np.isfinite(out).all():
        raise _fail(path, key, f"expected finite numbers, got {_show(value)}")
    return out


def _camera(path: Path, name: str, spec: Any) -> CameraRecipe:
    where = f"cameras.{name}"
    if isinstance(spec, str):
        spec = {"topic": spec}
    if not isinstance(spec, dict) or "topic" not in spec:
        raise _fail(path, where, f"expected a mapping with 'topic', got {_show(spec)}")
    _unknown(path, where, spec, _CAMERA_KEYS)
    text = {k: _string(path, f"{where}.{k}", spec.get(k))
            for k in ("topic", "camera_info", "frame_id", "calibration_file", "calibration_camera", "ee_frame")}
    calib_path = None
    if text["calibration_file"] is not None:
        calib_path = Path(text["calibration_file"])
        if not calib_path.is_absolute():
            calib_path = path.parent / calib_path
    parent = pose = None
    ext = spec.get("extrinsics")
    if ext is not None:
        if not isinstance(ext, dict) or set(ext) != {"parent", "xyz", "quat_xyzw"}:
            raise _fail(path, f"{where}.extrinsics",
                        "expected {parent: frame, xyz: [x, y, z], quat_xyzw: [x, y, z, w]}, "
                        f"got {_show(ext)}")
        parent = _string(path, f"{where}.extrinsics.parent", ext["parent"])
        try:
            pose = transform_from_xyz_quat(_vector(path, f"{where}.extrinsics.xyz", ext["xyz"], 3),
                                           _vector(path, f"{where}.extrinsics.quat_xyzw", ext["quat_xyzw"], 4))
        except GeometryError as exc:
            raise _fail(path, f"{where}.extrinsics", str(exc)) from None
    return CameraRecipe(name, text["topic"] or "", text["camera_info"], text["frame_id"], calib_path,
                        text["calibration_camera"], text["ee_frame"], parent, pose)


def _parse(path: Path) -> Any:
    """The recipe document (:func:`raydata.inputs.read_yaml`: bounded, safe loader, bounded aliases)."""
    try:
        data = read_yaml(path, MAX_RECIPE_BYTES, "recipe", MAX_RECIPE_NODES)
    except RaydataError as exc:
        raise ConversionError(str(exc)) from None
    return {} if data is None else data


def load_recipe(path: Path) -> Recipe:
    """Parse and check a recipe YAML. Raises ``ConversionError`` naming the file and key."""
    path = Path(path)
    data = _parse(path)
    if not isinstance(data, dict):
        raise ConversionError(f"{path}: a recipe is a YAML mapping, got {type(data).__name__}")
    unknown = set(map(str, data)) - _TOP_KEYS
    if unknown:
        raise ConversionError(f"{path}: unknown recipe keys {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    cameras = [_camera(path, _name(path, f"cameras.{n}", n), s)
               for n, s in _mapping(path, "cameras", data.get("cameras")).items()]
    time_source = _string(path, "time_source", data.get("time_source", "header"))
    if time_source not in ("header", "log"):
        raise _fail(path, "time_source", f"expected 'header' or 'log', got {_show(time_source)}")
    fps = _positive(path, "fps", data.get("fps"), MAX_FPS)
    tol = _positive(path, "sync_tolerance_ms", data.get("sync_tolerance_ms"), MAX_TOLERANCE_MS, zero_ok=True)
    episodes = _mapping(path, "episodes", data.get("episodes"))
    _unknown(path, "episodes", episodes, _EPISODE_KEYS)
    gap = _positive(path, "episodes.split_gap_s", episodes.get("split_gap_s"), MAX_SPLIT_GAP_S)
    state = {_name(path, f"state.{k}", k): _signals(path, f"state.{k}", v)
             for k, v in _mapping(path, "state", data.get("state")).items()}
    reference = _string(path, "reference_camera", data.get("reference_camera"))
    recipe = Recipe(
        cameras=cameras, world_frame=_string(path, "world_frame", data.get("world_frame")), fps=fps,
        reference_camera=reference, time_source=time_source,
        sync_tolerance_ns=int(tol * 1e6) if tol is not None else None,
        action=_signals(path, "action", data["action"]) if data.get("action") else [],
        state=state, split_gap_ns=int(gap * 1e9) if gap else None, task=_string(path, "task", data.get("task")))
    if recipe.reference_camera and recipe.reference_camera not in {c.name for c in cameras}:
        raise _fail(path, "reference_camera",
                    f"{recipe.reference_camera!r} is not among cameras {[c.name for c in cameras]}")
    return recipe
