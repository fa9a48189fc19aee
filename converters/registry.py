"""Finding the converter for a path: built-ins first, then ``raydata.converters`` entry points."""

from __future__ import annotations

import functools
import importlib
from importlib.metadata import entry_points
from pathlib import Path

from converters.base import Converter
from raydata.errors import ConversionError

# module:attribute of each built-in converter, tried in order.
BUILTIN = [
    "converters.ros:RosConverter",
    "converters.robosuite:RobosuiteConverter",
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


def converter_for(path: Path) -> Converter:
    path = Path(path)
    if not path.exists():
        raise ConversionError(f"{path}: no such file or directory")
    convs = _instances()
    for conv in convs:
        if conv.claims(path):
            return conv
    names = ", ".join(f"{c.name} ({c.description})" for c in convs) or "none installed"
    raise ConversionError(f"{path}: no converter recognises this file; converters: {names}")
