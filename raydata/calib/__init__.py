"""Camera calibration: calibration files, AprilTag and board detection, PnP, hand-eye, refinement.

``raydata calibrate`` (raydata/cli/calibrate_cmd.py) is the command-line front end of
:mod:`raydata.calib.workflow` (a ``CalibrationRequest`` run by ``run_calibration``); docs/calibrate.md
describes each mode.
"""

from raydata.calib.errors import CalibrationError, CalibrationFileError, DetectionError, HandEyeError
from raydata.calibration_files import CameraCalibration, detect_format, load_calibration_file, save_calibration_file

__all__ = [
    "CalibrationError",
    "CalibrationFileError",
    "CameraCalibration",
    "DetectionError",
    "HandEyeError",
    "detect_format",
    "load_calibration_file",
    "save_calibration_file",
]
