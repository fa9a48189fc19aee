"""Calibration errors. Each message names the file, frame, tag id or camera at fault."""

from __future__ import annotations

from raydata.errors import RaydataError


class CalibrationError(RaydataError, ValueError):
    """A calibration that cannot be computed or trusted from the inputs given."""


class CalibrationFileError(CalibrationError):
    """A calibration, tag layout or poses file that cannot be read or has the wrong content."""


class DetectionError(CalibrationError):
    """No usable tag/board observations (names the frames that had none)."""


class HandEyeError(CalibrationError):
    """Robot motions too few or too degenerate to solve hand-eye (reports the rotation spread)."""
