"""Calibration errors. Each message names the file, frame, tag id or camera at fault."""

from __future__ import annotations

# The two base classes live in raydata.errors: calibration-file I/O (raydata.calibration_files) sits below
# both this package and the converters, and raises them.
from raydata.errors import CalibrationError, CalibrationFileError

__all__ = ["CalibrationError", "CalibrationFileError", "DetectionError", "HandEyeError"]


class DetectionError(CalibrationError):
    """No usable tag/board observations (names the frames that had none)."""


class HandEyeError(CalibrationError):
    """Robot motions too few or too degenerate to solve hand-eye (reports the rotation spread)."""
