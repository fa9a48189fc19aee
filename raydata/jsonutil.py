"""Plain-data copies of values that hold numpy arrays and scalars, for JSON and YAML output.

One conversion for every writer of JSON (``--json`` output, reports) and YAML (calibration files):
numpy arrays become nested lists, numpy scalars Python numbers, tuples lists, paths strings and
mapping keys strings. Other values pass through unchanged (YAML writes dates; ``json`` raises on them).
"""

from __future__ import annotations

import json
from os import PathLike
from typing import Any

import numpy as np

__all__ = ["dumps", "plain"]

_SCALARS = (str, int, float, bool, type(None))


def plain(value: Any) -> Any:
    """A copy of ``value`` with numpy values, tuples, paths and non-string keys made plain.

    >>> plain({"K": np.eye(2), 1: (np.float32(0.5), "x")})
    {'K': [[1.0, 0.0], [0.0, 1.0]], '1': [0.5, 'x']}
    """
    if isinstance(value, _SCALARS):
        return value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, PathLike):
        return str(value)
    return value


def dumps(value: Any, indent: int | None = 2) -> str:
    """``json.dumps`` of :func:`plain` ``(value)``."""
    return json.dumps(plain(value), indent=indent)
