"""Finding the converter for a path: built-ins first, then ``raydata.converters`` entry points."""

from __future__ import annotations

import functools
import importlib
from importlib.metadata import entry_points
from pathlib import Path

from converters.base import Converter
from raydata.errors import ConversionError
from raydata.inputs import check_input

# module:attribute of each built-in converter, tried in order.
BUILTIN = [
    "converters.ros:RosConverter",
    "converters.robosuite:RobosuiteConverter",
    "converters.lerobot:LeRobotConverter",
]


@functools.cache
def _instances() -> tuple[Converter, ...]:
    """Every converter, built once per process: building them imports their format libraries
    (about a second), and they hold no per-run state."""
    found: list[Converter] = []
    for spec in BUILTIN:
        module, attr = spec.split(":")
        found.append(getattr(importlib.import_module(module), attr)())
    for ep in entry_points(group="raydata.converters"):
        found.append(ep.load()())
    return tuple(found)


def available_converters() -> list[Converter]:
    """Built-in converters in :data:`BUILTIN` order, then entry-point ones (the same instances on every call)."""
    return list(_instances())


def converter_named(name: str) -> Converter:
    """The converter whose ``name`` is ``name`` (as :attr:`Source.converter` records it)."""
    for conv in _instances():
        if conv.name == name:
            return conv
    raise ConversionError(f"no converter named {name!r}; converters: {', '.join(c.name for c in _instances())}")


def unclaimed_hint(path: Path) -> str | None:
    """What to pass instead of ``path`` when it is part of a recording no converter takes alone
    (a ROS 2 bag's ``.db3`` / ``.mcap`` storage file or its ``metadata.yaml``); ``None`` otherwise."""
    path = Path(path)
    name = path.name.lower()
    if name == "metadata.yaml" or path.suffix.lower() in (".db3", ".sqlite3"):
        bag = path.parent
        if (bag / "metadata.yaml").is_file():
            return f"it is part of the ROS 2 bag {bag}: pass the bag directory"
        return (f"it looks like part of a ROS 2 bag, but {bag} has no metadata.yaml "
                "(`ros2 bag reindex` recreates it): pass the bag directory")
    return None


def converter_for(path: Path) -> Converter:
    """The first converter that claims ``path``. Raises ``InputError`` for paths that cannot be read
    safely (missing, symlink loop, FIFO, device) and ``ConversionError`` when none claims it."""
    path = Path(path)
    check_input(path)  # before any converter opens it: a FIFO would block, a loop would raise
    convs = _instances()
    for conv in convs:
        if conv.claims(path):
            return conv
    hint = unclaimed_hint(path)
    if hint:
        raise ConversionError(f"{path}: no converter recognises this file: {hint}")
    names = ", ".join(f"{c.name} ({c.description})" for c in convs) or "none installed"
    raise ConversionError(f"{path}: no converter recognises this file; converters: {names}")
