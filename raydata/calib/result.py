"""The result of one camera's calibration, as printed by ``raydata calibrate --json``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from raydata.calib.files import CameraCalibration
from raydata.geometry import Distortion


@dataclass
class FrameObservation:
    """Detected image points of one frame and the target points (in the target's frame) they match."""

    name: str
    image_points: np.ndarray  # (N, 2) pixels
    object_points: np.ndarray  # (N, 3) metres, in the frame the mode solves in
    ids: np.ndarray  # (N,) tag id * 4 + corner, or board corner index


@dataclass
class CalibrationResult:
    """One camera's calibration with its residuals.

    ``cam_from_world`` for static cameras, ``cam_from_ee`` for wrist cameras. ``frames_rejected``
    maps a frame name to why it was left out. ``per_frame_rms_px`` is after refinement.
    """

    camera: str
    method: str
    height: int
    width: int
    K: np.ndarray
    distortion: Distortion | None
    reprojection_rms_px: float
    frames_used: list[str]
    frames_rejected: dict[str, str]
    per_frame_rms_px: dict[str, float]
    cam_from_world: np.ndarray | None = None
    cam_from_ee: np.ndarray | None = None
    rms_before_refinement_px: float | None = None
    refinement: str = "none"
    extra: dict[str, Any] = field(default_factory=dict)

    def public_extra(self) -> dict[str, Any]:
        """``extra`` without the raw observations (kept in memory for the report only)."""
        return {k: v for k, v in self.extra.items() if k != "observations"}

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "camera": self.camera,
            "method": self.method,
            "height": self.height,
            "width": self.width,
            "K": self.K.tolist(),
            "distortion_model": self.distortion.model if self.distortion else "none",
            "distortion": list(self.distortion.coeffs) if self.distortion else [],
        }
        if self.cam_from_world is not None:
            out["cam_from_world"] = self.cam_from_world.tolist()
        if self.cam_from_ee is not None:
            out["cam_from_ee"] = self.cam_from_ee.tolist()
        out.update(
            reprojection_rms_px=self.reprojection_rms_px,
            rms_before_refinement_px=self.rms_before_refinement_px,
            refinement=self.refinement,
            frames_used=len(self.frames_used),
            frames_rejected=len(self.frames_rejected),
            rejected=self.frames_rejected,
            per_frame_rms_px=self.per_frame_rms_px,
            **self.public_extra(),
        )
        return out

    def to_calibration(self) -> CameraCalibration:
        return CameraCalibration(
            name=self.camera, height=self.height, width=self.width, K=self.K, distortion=self.distortion,
            cam_from_world=self.cam_from_world, cam_from_ee=self.cam_from_ee,
            extra={"method": self.method, "reprojection_rms_px": self.reprojection_rms_px,
                   "frames_used": len(self.frames_used), **self.public_extra()},
        )
