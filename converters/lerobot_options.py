"""Options of the LeRobot converter (``raydata convert --calibration CAM=FILE``); plain values that pickle
into workers. Its own module so that :mod:`converters.base` can build them without importing the converter."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from raydata.errors import ConversionError, RaydataError


class _Run(Protocol):
    """The part of a :class:`converters.base.ConvertOptions` the check reads (base imports this module)."""

    cameras: list[str] | None


@dataclass(frozen=True)
class LeRobotOptions:
    """What a conversion of LeRobot datasets takes beyond the store output and the cameras (a
    :attr:`ConvertOptions.formats` entry; the converter reads ``options.format_options(LeRobotOptions)``).

    ``calibration``: camera name -> calibration file (``--calibration CAM=FILE``; any format
    :func:`raydata.calibration_files.load_calibration_file` reads): K, distortion and
    ``cam_from_world`` (or ``cam_from_ee`` composed with the end-effector pose state) for cameras
    without geometry columns, replacing those columns where they exist.
    """

    calibration: dict[str, Path] | None = None

    def __post_init__(self) -> None:
        if self.calibration is None:
            return
        if not isinstance(self.calibration, dict):
            raise ConversionError(f"calibration must map camera names to files, got {type(self.calibration).__name__}")
        object.__setattr__(self, "calibration", {str(cam): Path(path) for cam, path in self.calibration.items()})

    def check(self, options: _Run) -> None:
        """Each file readable as a calibration file, for a camera the run keeps: one line naming it, before
        any source is read (a few kB each; the converter reads them again)."""
        from raydata.calibration_files import load_calibration_file

        calibration = self.calibration or {}
        unknown = sorted(set(calibration) - set(options.cameras)) if options.cameras else []
        if unknown:
            raise ConversionError(f"--calibration {unknown[0]}: not one of the cameras chosen with --cameras "
                                  f"({', '.join(options.cameras or [])})")
        for cam, path in calibration.items():
            try:
                load_calibration_file(path)
            except RaydataError as exc:
                raise ConversionError(f"--calibration {cam}: {exc}") from None
