"""Finding the converter for a path: built-ins first, then ``raydata.converters`` entry points."""

from __future__ import annotations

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


def available_converters() -> list[Converter]:
    found: list[Converter] = []
    for spec in BUILTIN:
        module, attr = spec.split(":")
        found.append(getattr(importlib.import_module(module), attr)())
    for ep in entry_points(group="raydata.converters"):
        found.append(ep.load()())
    return found


def converter_for(path: Path) -> Converter:
    path = Path(path)
    if not path.exists():
        raise ConversionError(f"{path}: no such file or directory")
    convs = available_converters()
    for conv in convs:
        if conv.claims(path):
            return conv
    names = ", ".join(f"{c.name} ({c.description})" for c in convs) or "none installed"
    raise ConversionError(f"{path}: no converter recognises this file; converters: {names}")
