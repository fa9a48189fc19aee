"""Optional dependencies: imported where they are used, with one message naming the extra to install.

A core install (``pip install raydata``) converts MCAP and ROS bags; simulation, calibration with
COLMAP, training, ``s3://`` stores and Ray come with extras (``raydata[sim]``, ``[calib]``, ``[train]``,
``[s3]``, ``[ray]``).
Code that needs one of those imports it through :func:`require_package`, never at module import
time, so the modules that merely mention it (the converter registry, the CLI) load without it.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from raydata.errors import MissingDependencyError as MissingDependencyError


def require_package(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingDependencyError` saying how to install it.

    ``extra`` is the ``raydata[extra]`` that declares the package; ``purpose`` completes
    "<purpose> needs package <module>", e.g. ``"rendering robosuite demos"``.

    >>> require_package("json", "core", "parsing").__name__
    'json'
    >>> try:
    ...     require_package("no_such_module_xyz", "sim", "rendering robosuite demos")
    ... except MissingDependencyError as exc:
    ...     print(exc)
    rendering robosuite demos needs package no_such_module_xyz, which is not installed: pip install 'raydata[sim]'
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        # A package that is installed but fails to import (a broken native library) says why.
        missing = getattr(exc, "name", None) in (module, module.split(".")[0])
        detail = "which is not installed" if missing else f"which failed to import ({exc})"
        raise MissingDependencyError(f"{purpose} needs package {module}, {detail}: pip install "
                                     f"'raydata[{extra}]'") from None
