"""MJCF model XML as stored in demo files: asset-path repair, camera edits, compiling.

Demo files embed the model XML of the recording machine, whose mesh and texture paths point into
that machine's robosuite checkout. :func:`repair_asset_paths` maps every path below a ``robosuite``
directory to the installed package (as robosuite's ``edit_model_xml`` does) and then insists that
every referenced file exists, so a model that cannot be repaired fails with the missing files named.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from raydata.sim.errors import SimError

_ORIENTATION_ATTRS = ("quat", "axisangle", "xyaxes", "zaxis", "euler")


def _parse(xml: str) -> ET.Element:
    try:
        return ET.fromstring(xml)
    except ET.ParseError as exc:
        raise SimError(f"model XML does not parse: {exc}") from None


def installed_robosuite_root() -> Path:
    """The installed ``robosuite`` package directory (its ``models/assets`` hold meshes/textures)."""
    import robosuite

    return Path(robosuite.__file__).resolve().parent


def repair_asset_paths(xml: str, robosuite_root: Path | None = None) -> str:
    """``xml`` with asset paths remapped to the installed robosuite; raises if files stay missing."""
    root_dir = robosuite_root or installed_robosuite_root()
    root = _parse(xml)
    missing: list[str] = []
    for elem in root.iter():
        old = elem.get("file")
        if old is None:
            continue
        parts = old.replace("\\", "/").split("/")
        if "robosuite" in parts:
            last = len(parts) - 1 - parts[::-1].index("robosuite")
            new = str(root_dir.joinpath(*parts[last + 1 :]))
            elem.set("file", new)
        else:
            new = old
        if not os.path.isfile(new):
            missing.append(old)
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise SimError(
            f"model XML references {len(missing)} asset file(s) that exist neither at the recorded path nor "
            f"in the installed robosuite ({root_dir}): {', '.join(missing[:3])}{more}"
        )
    return ET.tostring(root, encoding="unicode")


def compile_model(xml: str) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise SimError(f"MuJoCo cannot compile the model XML: {str(exc).strip()}") from None


def _fmt(values: ArrayLike) -> str:
    # repr-precision floats: the compiled model gets back exactly the values that were written.
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel())


@dataclass(frozen=True)
class CameraSpec:
    """A camera pose relative to its parent body (MuJoCo axes: looks along -z, y up).

    ``quat`` is MuJoCo's ``(w, x, y, z)``. ``fovy`` (degrees) is set only on added cameras.
    """

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    fovy: float | None = None


def set_camera_poses(xml: str, cameras: list[CameraSpec]) -> str:
    """``xml`` with the named existing cameras moved to the given local poses."""
    root = _parse(xml)
    by_name = {c.get("name"): c for c in root.iter("camera")}
    for spec in cameras:
        elem = by_name.get(spec.name)
        if elem is None:
            raise SimError(f"model XML has no camera {spec.name!r}; cameras: {', '.join(n for n in by_name if n)}")
        for attr in _ORIENTATION_ATTRS:
            elem.attrib.pop(attr, None)
        elem.set("pos", _fmt(spec.pos))
        elem.set("quat", _fmt(spec.quat))
    return ET.tostring(root, encoding="unicode")


def set_body_positions(xml: str, positions: dict[str, ArrayLike]) -> str:
    """``xml`` with the named bodies moved to the given positions (relative to their parents, metres)."""
    root = _parse(xml)
    by_name = {b.get("name"): b for b in root.iter("body")}
    for name, pos in positions.items():
        elem = by_name.get(name)
        if elem is None:
            raise SimError(f"model XML has no body {name!r}")
        elem.set("pos", _fmt(pos))
    return ET.tostring(root, encoding="unicode")


def add_cameras(xml: str, cameras: list[CameraSpec]) -> str:
    """``xml`` with new world-fixed cameras in ``<worldbody>`` (poses are world poses)."""
    root = _parse(xml)
    existing = {c.get("name") for c in root.iter("camera")}
    world = root.find("worldbody")
    if world is None:
        raise SimError("model XML has no <worldbody>")
    for spec in cameras:
        if spec.name in existing:
            raise SimError(f"cannot add camera {spec.name!r}: the model already has a camera of that name")
        attrs = {"name": spec.name, "mode": "fixed", "pos": _fmt(spec.pos), "quat": _fmt(spec.quat)}
        if spec.fovy is not None:
            attrs["fovy"] = repr(float(spec.fovy))
        ET.SubElement(world, "camera", attrs)
    return ET.tostring(root, encoding="unicode")
