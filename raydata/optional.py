"""Optional dependencies: imported where they are used, with one message naming the extra to install.

A core install (``pip install .`` in a checkout; raydata is not on PyPI) converts MCAP and ROS bags;
simulation, calibration with COLMAP, training, ``s3://`` stores and Ray come with extras (``raydata[sim]``,
``[calib]``, ``[train]``, ``[s3]``, ``[ray]``).
Code that needs one of those imports it through :func:`require_package`, never at module import
time, so the modules that merely mention it (the converter registry, the CLI) load without it.
"""

from __future__ import annotations

import importlib
import logging
import warnings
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
    rendering robosuite demos needs package no_such_module_xyz, which is not installed: install the raydata[sim]
    extra (pip install '.[sim]' in a raydata checkout)
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        # A package that is installed but fails to import (a broken native library) says why.
        missing = getattr(exc, "name", None) in (module, module.split(".")[0])
        detail = "which is not installed" if missing else f"which failed to import ({exc})"
        # raydata is installed from a checkout or a wheel (docs/install.md), not by name from an index
        raise MissingDependencyError(f"{purpose} needs package {module}, {detail}: install the raydata[{extra}] "
                                     f"extra (pip install '.[{extra}]' in a raydata checkout)") from None


#: Loggers of third-party packages that print around raydata's own output (banners, import warnings).
_NOISY_LOGGERS = ("robosuite_logs", "robosuite", "ray", "rerun", "mujoco", "absl")
#: Packages whose Python warnings (deprecations, "no private macro file") are not the user's business.
_NOISY_PACKAGES = ("robosuite", "ray", "rerun", "mujoco", "timm", "torch", "av")
_verbose = False


class _OnlyErrors(logging.Filter):
    """A logger filter: only errors pass. A filter, not a level, because robosuite sets its logger's
    level when it is imported, after raydata has set it."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


_ONLY_ERRORS = _OnlyErrors()


def set_verbose(on: bool) -> None:
    """``--verbose``: let third-party packages print their own warnings and banners; else only their errors.

    Called as a command starts, before any of those packages is imported (they are imported where
    used, through :func:`require_package`), so their import-time output is filtered too.
    """
    global _verbose
    _verbose = bool(on)
    for name in _NOISY_LOGGERS:
        logger = logging.getLogger(name)
        (logger.removeFilter if _verbose else logger.addFilter)(_ONLY_ERRORS)
    if _verbose:
        ours = {rf"{p}(\.|$)" for p in _NOISY_PACKAGES}  # (action, message, category, module, lineno)
        warnings.filters[:] = [f for f in warnings.filters  # type: ignore[index]  # a list at run time
                               if not (f[0] == "ignore" and f[3] is not None and f[3].pattern in ours)]
        return
    for package in _NOISY_PACKAGES:
        # anchored: a bare "ray" would also match (and hide) raydata's own warnings
        warnings.filterwarnings("ignore", module=rf"{package}(\.|$)")
